"""One run at a time on a real rig: a second run is refused before it touches the DAQ,
the CAN bus or an output folder, naming the run that holds the rig; the lock goes with
its process however that ends. The holder is a real second process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from bench.run import run
from drivers.config import load_rig_config
from drivers.rig_lock import RigBusyError, holding, resources
from tests.cli_helpers import cli_in_process
from tests.plan_helpers import first_case
from tests.rig_helpers import ni_rig


@pytest.fixture
def lock_dir(tmp_path, monkeypatch):
    d = tmp_path / "locks"
    monkeypatch.setenv("PRVBENCH_LOCK_DIR", str(d))
    return d


def hold_in_another_process(rig_path, out: str = "/data/first-run") -> subprocess.Popen:
    """A second process holding the rig (as a run would), until killed."""
    code = textwrap.dedent(f"""
        import sys, time
        from drivers.config import load_rig_config
        from drivers.rig_lock import holding
        with holding(load_rig_config({str(rig_path)!r}), {str(out)!r}):
            print("held", flush=True)
            time.sleep(120)
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_second_run_on_a_busy_rig_is_refused_before_it_touches_anything(
        tmp_path, lock_dir, monkeypatch):
    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch)
    rig = ni_rig(tmp_path)
    holder = hold_in_another_process(rig.origin)
    try:
        with pytest.raises(RigBusyError) as e:
            run(first_case(), rig, tmp_path / "out", report=False, rrd=False,
                catalogue=False)
        msg = str(e.value)
        for part in ("daq nidaqmx Dev1 is in use by another prvbench run",
                     f"pid {holder.pid}", "writing /data/first-run",
                     "refused before any output or CAN frame is sent"):
            assert part in msg, (part, msg)
        assert not (tmp_path / "out").exists()
        assert dbl.FakeTask.instances == []          # no task made, no line written
        # the CLI: exit 2 with the message, an earlier run's folder left as it was
        (tmp_path / "o").mkdir()
        (tmp_path / "o" / "run.json").write_text("{}")
        r = cli_in_process("run", "--rig", rig.origin, "--out", tmp_path / "o", "--yes",
                           "--overwrite", "--no-catalogue")
        assert r.returncode == 2 and "is in use by another prvbench run" in r.stderr
        assert (tmp_path / "o" / "run.json").read_text() == "{}"
        # devices: reported, not probed (verifying the tasks could disturb that run)
        r = cli_in_process("devices", "--rig", rig.origin)
        assert r.returncode == 1 and "in use by another prvbench run" in r.stdout
        assert "not probed" in r.stdout and dbl.FakeTask.instances == []
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(10)
    # killed: the kernel dropped its lock, nothing stale is left to clear
    with holding(rig):
        pass


def test_the_lock_is_held_for_the_run_and_reentrant_in_its_process(tmp_path, lock_dir):
    rig = ni_rig(tmp_path)
    assert resources(rig) == ["daq nidaqmx Dev1", "can socketcan can0"]
    with holding(rig, "a"), holding(rig, "a"):     # the CLI holds it, then run() again
        probe = subprocess.run([sys.executable, "-c", textwrap.dedent(f"""
            from drivers.config import load_rig_config
            from drivers.rig_lock import RigBusyError, holding
            try:
                with holding(load_rig_config({str(rig.origin)!r})):
                    print("taken")
            except RigBusyError:
                print("busy")
        """)], capture_output=True, text=True, timeout=60)
        assert probe.stdout.strip() == "busy", probe.stderr
    with holding(rig):                              # released: taken again (non-blocking)
        pass


def test_a_run_writing_a_folder_holds_it_on_any_rig(tmp_path, lock_dir):
    """A second run into the folder of a run still writing (a second terminal, with
    --overwrite) removed that run's recordings under it; two started together wrote
    each other's files. The folder is held for the run, simulated rig too; the second
    is refused before it touches the folder."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "fig4_V105_q10_r1.mcap").write_bytes(b"the first run's knock")
    holder = hold_in_another_process("sim", str(out))
    try:
        with pytest.raises(RigBusyError, match=rf"the output folder {out} is in use by "
                                               rf"another prvbench run \(pid {holder.pid}"):
            run(first_case(), load_rig_config("sim"), out, overwrite=True, report=False,
                rrd=False, catalogue=False)
        r = cli_in_process("run", "--speed", "max", "--yes", "--no-catalogue", "--overwrite",
                           "--out", out)
        assert r.returncode == 2 and f"the output folder {out} is in use" in r.stderr
        assert [p.name for p in out.iterdir()] == ["fig4_V105_q10_r1.mcap"]
        # another folder on the same simulated rig is free: concurrent runs stay a feature
        other = run(first_case(), load_rig_config("sim").with_sim(speed="max"),
                    tmp_path / "other", report=False, rrd=False, catalogue=False)
        assert other.outcome == "done"
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(10)
    with holding(load_rig_config("sim"), out):      # its holder gone: free again
        pass


def test_simulated_rigs_take_no_lock(lock_dir):
    """Each simulated rig is its own process's (its virtual CAN bus too): concurrent
    simulated runs are a feature (tests, studies), not a hazard."""
    assert resources(load_rig_config("sim")) == []
    with holding(load_rig_config("sim")):
        pass
    assert not lock_dir.exists()


def test_a_lock_file_this_user_cannot_write_still_locks(tmp_path, lock_dir, monkeypatch):
    """Another user's lock file (not writable here; this machine has no second user who
    can run Python, so the refusal of the write is simulated): flock needs no write
    access, so the rig is still held and a busy rig still refused, never a traceback."""
    import drivers.rig_lock as rl

    rig = ni_rig(tmp_path)
    real_open = os.open

    def open_as_another_user(path, flags, *mode):
        # another user's existing file (one that is not there is made, and ours)
        if str(path).startswith(str(lock_dir)) and flags & os.O_RDWR and \
                os.path.lexists(path):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, flags, *mode)

    with holding(rig, "x"):
        pass                                       # the files exist, as another's would
    monkeypatch.setattr(rl.os, "open", open_as_another_user)
    with holding(rig, "x"):                        # free: taken read-only
        pass
    monkeypatch.setattr(rl.os, "open", real_open)
    holder = hold_in_another_process(rig.origin)
    try:
        monkeypatch.setattr(rl.os, "open", open_as_another_user)
        with pytest.raises(RigBusyError, match=f"pid {holder.pid}"), holding(rig, "x"):
            pass
    finally:
        monkeypatch.setattr(rl.os, "open", real_open)
        holder.send_signal(signal.SIGKILL)
        holder.wait(10)


def test_a_lock_folder_that_cannot_be_made_is_a_clear_refusal(tmp_path, monkeypatch):
    (tmp_path / "a-file").write_text("")
    monkeypatch.setenv("PRVBENCH_LOCK_DIR", str(tmp_path / "a-file" / "locks"))
    rig = ni_rig(tmp_path)
    with pytest.raises(RigBusyError, match=r"cannot be made or opened .*PRVBENCH_LOCK_DIR"), \
            holding(rig):
        pass


def test_a_planted_symlink_or_link_is_refused_and_its_target_untouched(tmp_path, lock_dir):
    """The locks live in a folder every user may write: a lock file replaced by a
    symlink (or a hard link) to another file must never be followed and truncated."""
    rig = ni_rig(tmp_path)
    with holding(rig):
        pass
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me")
    [lock] = [f for f in lock_dir.iterdir() if f.name.startswith("daq")]
    lock.unlink()
    lock.symlink_to(victim)
    with pytest.raises(RigBusyError, match="cannot be made or opened"), holding(rig):
        pass
    lock.unlink()
    os.link(victim, lock)
    with pytest.raises(RigBusyError, match="not a plain lock file"), holding(rig):
        pass
    assert victim.read_text() == "keep me"


def test_an_output_folders_lock_file_goes_with_its_run(tmp_path, lock_dir, monkeypatch):
    """One lock file per output folder ever written piled up in the lock folder: it is
    removed as its run releases it (a rig's hardware locks stay). A run that opened the
    file just before it went locks the file made after it, never the removed one, so two
    runs can never both hold one folder."""
    import fcntl

    import drivers.rig_lock as rl

    rig = ni_rig(tmp_path)
    with holding(rig, tmp_path / "out"):
        held = sorted(p.name for p in lock_dir.iterdir())
        assert len(held) == 3 and any(n.startswith("output_folder") for n in held)
    assert sorted(p.name for p in lock_dir.iterdir()) == \
        [n for n in held if not n.startswith("output_folder")]
    r = run(first_case(), load_rig_config("sim").with_sim(speed="max"), tmp_path / "o",
            report=False, rrd=False, catalogue=False)
    assert r.outcome == "done" and not [p for p in lock_dir.iterdir()
                                        if p.name.startswith("output_folder")]
    # the race: the file this run opened is removed by its last holder and made anew by
    # a third run before this one locks it
    real_flock, raced = fcntl.flock, []

    def flock(fd, op):
        if not raced and op & fcntl.LOCK_EX:
            raced.append(fd)
            path = rl._path(rl.output_resource(tmp_path / "raced"))
            path.unlink()
            path.write_text("")
        return real_flock(fd, op)

    monkeypatch.setattr(rl.fcntl, "flock", flock)
    with holding(load_rig_config("sim"), tmp_path / "raced"):
        monkeypatch.setattr(rl.fcntl, "flock", real_flock)
        assert raced
        probe = subprocess.run([sys.executable, "-c", textwrap.dedent(f"""
            from drivers.config import load_rig_config
            from drivers.rig_lock import RigBusyError, holding
            try:
                with holding(load_rig_config("sim"), {str(tmp_path / "raced")!r}):
                    print("taken")
            except RigBusyError:
                print("busy")
        """)], capture_output=True, text=True, timeout=60)
        assert probe.stdout.strip() == "busy", probe.stdout + probe.stderr
