"""The run catalogue on real databases: SQLite always, PostgreSQL in a throwaway cluster
bound to 127.0.0.1; idempotent ingest, queries, concurrent writers, a killed run, the
schema version, and drift on a simulated worn valve."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from analysis.catalogue import Catalogue, CatalogueError
from analysis.catalogue.drift import drift
from bench.plan import load_plan
from bench.run import run
from drivers.config import load_rig_config
from tests.cli_helpers import cli_in_process
from tests.cli_process import cli_process
from tests.net_helpers import free_port
from tests.plan_helpers import one_case_plan


def short_plan(reps: int = 1):
    plan = load_plan()
    return replace(plan, cases=(replace(plan.cases[0], repetitions=reps),))


def sim(**kw):
    return load_rig_config("sim").with_sim(speed="max", **kw)


def cli(*args, env=None):
    return cli_in_process(*args, env=env)


@pytest.fixture
def sqlite_url(tmp_path):
    return f"sqlite:///{tmp_path / 'cat.sqlite'}"


# -- a real PostgreSQL server -------------------------------------------------------------
def _pg_bin() -> Path | None:
    for d in sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True):
        if (d / "initdb").exists() and (d / "pg_ctl").exists():
            return d
    found = shutil.which("pg_ctl")
    return Path(found).parent if found else None


@pytest.fixture(scope="module")
def postgres_url(tmp_path_factory):
    """A throwaway PostgreSQL cluster (Debian's package: initdb + pg_ctl) listening on
    127.0.0.1 only, on a free port; run as the postgres user when the tests run as root
    (initdb refuses root). Skipped, saying so, only where no binaries can be had."""
    bindir = _pg_bin()
    if bindir is None:
        pytest.skip("no PostgreSQL binaries (apt-get install postgresql; .ci/run does)")
    import tempfile

    # not under pytest's root-only temporary folder: the server's user must reach it
    base = Path(tempfile.mkdtemp(prefix="prvbench-pg-"))
    data, sock = base / "data", base / "sock"
    sock.mkdir()
    as_user: list[str] = []
    if os.geteuid() == 0:
        shutil.chown(base, "postgres")
        shutil.chown(sock, "postgres")
        as_user = ["runuser", "-u", "postgres", "--"]
    port = free_port()
    subprocess.run([*as_user, str(bindir / "initdb"), "-D", str(data), "--auth=trust",
                    "-U", "postgres", "--no-sync"], check=True, capture_output=True)
    opts = f"-c listen_addresses=127.0.0.1 -p {port} -k {sock} -c fsync=off"
    subprocess.run([*as_user, str(bindir / "pg_ctl"), "-D", str(data), "-o", opts, "-w",
                    "-l", str(base / "log"), "start"], check=True, capture_output=True)
    try:
        yield f"postgresql://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*as_user, str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate",
                        "stop"], capture_output=True)
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'cat.sqlite'}"
    pg = request.getfixturevalue("postgres_url")
    with Catalogue(pg) as cat:               # a fresh schema per test
        from analysis.catalogue.schema import metadata

        metadata.drop_all(cat.engine)
        with cat.engine.begin() as conn:
            conn.exec_driver_sql("DROP TABLE IF EXISTS alembic_version")
    return pg


def test_postgres_listens_on_loopback_only(postgres_url):
    from tests.net_helpers import LOOPBACK, listening

    port = int(postgres_url.rsplit(":", 1)[1].split("/")[0])
    addrs = listening(port)
    assert addrs and all(a in LOOPBACK for a in addrs)


# -- writing and reading ------------------------------------------------------------------
def test_a_run_writes_its_valve_runs_knocks_features_and_events(url, tmp_path):
    r = run(short_plan(2), sim(), tmp_path / "a", report=False, rrd=False, catalogue=url,
            valve=("R900-0001", "NG6 3-way PRV"))
    assert r.outcome == "done"
    with Catalogue(url) as cat:
        runs = cat.runs()
        assert len(runs) == 1 and runs[0]["status"] == "complete"
        assert runs[0]["verdict"] == r.verdict.verdict.value
        # a simulated valve is filed apart: its knocks never join a real R900-0001's
        assert runs[0]["valve_serial"] == "sim:R900-0001" and runs[0]["knocks_done"] == 2
        assert r.catalogue_valve == "sim:R900-0001" and cat.knocks("R900-0001") == []
        ks = cat.knocks("sim:R900-0001")
        assert len(ks) == 2 and all(k["p2v_max_bar"] > 40 for k in ks)
        valves = cat.valves()
        assert valves[0]["serial"] == "sim:R900-0001" and valves[0]["runs"] == 1
        assert valves[0]["valve_type"] == "NG6 3-way PRV"
    # ingesting the same recordings again adds nothing: a recording is its content hash
    rc = cli("catalogue", "ingest", str(tmp_path / "a"), "--catalogue", url)
    assert rc.returncode == 0 and "ingested 0 knock(s)" in rc.stdout and "2 already" in \
        rc.stdout


def test_ingest_is_idempotent_and_queries_print_json_and_csv(url, tmp_path):
    run(short_plan(2), sim(), tmp_path / "a", report=False, rrd=False, catalogue=False,
        valve=("V-7", "NG6"))
    r1 = cli("catalogue", "ingest", str(tmp_path / "a"), "--catalogue", url)
    r2 = cli("catalogue", "ingest", str(tmp_path / "a"), "--catalogue", url)
    assert "ingested 2 knock(s)" in r1.stdout and "ingested 0 knock(s)" in r2.stdout
    # a knock is counted once whatever file holds it: a copy converted to another codec
    # (other bytes) was ingested as a second knock of the valve's history
    small = tmp_path / "archive" / "small.mcap"
    small.parent.mkdir()
    conv = cli("recordings", "convert", str(next((tmp_path / "a").glob("*_r1.mcap"))),
               "-o", str(small), "--sample-codec", "f32delta")
    assert conv.returncode == 0, conv.stderr
    r3 = cli("catalogue", "ingest", str(small.parent), "--catalogue", url)
    assert "ingested 0 knock(s)" in r3.stdout and "(1 already there)" in r3.stdout, r3.stdout
    # a shell glob of the run's folder: run.json is no recording, not an INCOMPLETE knock
    # of a run that "did not finish" (it was filed as one)
    r4 = cli("catalogue", "ingest", *map(str, sorted((tmp_path / "a").iterdir())),
             "--catalogue", url)
    assert r4.returncode == 0 and "ingested 0 knock(s)" in r4.stdout, r4.stdout + r4.stderr
    assert "note: read as the run's record: " in r4.stderr and "run.json" in r4.stderr
    j = json.loads(cli("catalogue", "knocks", "--valve", "sim:V-7", "--json", "--catalogue",
                       url).stdout)
    assert len(j) == 2 and {k["case_id"] for k in j} == {"V105_q10"}
    csv = cli("catalogue", "runs", "--valve", "sim:V-7", "--csv", "--catalogue", url).stdout
    assert csv.splitlines()[0].startswith("run_uid,started_utc,plan,valve_serial")
    assert len(csv.splitlines()) == 2
    v = json.loads(cli("catalogue", "valves", "--json", "--catalogue", url).stdout)
    # one run: no chart yet, so not judged (it read "no", a claim no chart made)
    assert v[0]["serial"] == "sim:V-7" and v[0]["drift"] == "not charted yet"
    d = cli("catalogue", "drift", "--valve", "sim:V-7", "--catalogue", url)
    assert d.returncode == 0 and "no drift judged: no chart yet" in d.stdout
    assert "not charted yet: sim:V-7 (1 run(s)" in d.stdout and "\nno drift\n" not in d.stdout
    feats = cli("catalogue", "knocks", "--valve", "sim:V-7", "--feature", "x_max_mm",
                "--catalogue", url)
    assert feats.returncode == 0 and "x_max_mm" in feats.stdout
    # a serial the catalogue does not hold is an error naming the closest, never an
    # empty table or "no drift" (exit 0)
    for action in ("drift", "knocks", "runs"):
        r = cli("catalogue", action, "--valve", "V-7", "--catalogue", url)
        assert r.returncode == 2, (action, r.stdout, r.stderr)
        assert "--valve 'V-7': no such valve in" in r.stderr and \
            "did you mean 'sim:V-7'?" in r.stderr and "Traceback" not in r.stderr
    # ... and so is a case or a feature its knocks do not have: a misspelt one read as
    # an empty table or an empty column, exit 0, in the CSV or JSON automation reads
    for option, asked, hint in (("--case", "v105_q10", "did you mean 'V105_q10'?"),
                                ("--case", "V999", "(V105_q10)"),
                                ("--feature", "p2v_max", "'p2v_max_bar'"),
                                ("--feature", "x_max_mm nonsense", "(")):
        r = cli("catalogue", "knocks", "--valve", "sim:V-7", "--csv", "--catalogue", url,
                option, *asked.split())
        assert r.returncode == 2 and r.stdout == "", (option, asked, r.stdout, r.stderr)
        bad = asked.split()[-1]
        assert f"{option} {bad!r}: not in the " in r.stderr and hint in r.stderr, r.stderr
    r = cli("catalogue", "knocks", "--valve", "sim:V-7", "--csv", "--catalogue", url,
            "--case", "V105_q10", "--feature", "p2v_max_bar", "x_max_mm")
    assert r.returncode == 0 and len(r.stdout.splitlines()) == 3, r.stderr
    assert all(line.split(",")[-1] for line in r.stdout.splitlines()[1:])


def start_of_knock_chunk(path) -> int:
    """The byte offset of the MCAP chunk holding the knock: a copy cut there misses the
    knock's window. (Half the file, as this test cut before, held the whole window when
    a case's stop read a few chunks more: a copy that was no cut-off knock at all.)"""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        fired = next(m.log_time for _, ch, m in reader.iter_messages(topics=["/events"])
                     if b'"kind": "knock_fired"' in m.data)
        chunks = reader.get_summary().chunk_indexes
    return next(c.chunk_start_offset for c in chunks
                if c.message_start_time <= fired <= c.message_end_time)


def test_a_whole_knock_replaces_what_a_cut_off_copy_of_it_left(url, tmp_path):
    """The catalogue kept the first file of a knock: a recording ingested while it was
    still being copied (or its recovered, cut-off copy) stayed an INCOMPLETE knock
    without features when the whole file came, which was skipped as "already there"."""
    import shutil

    from recordings import recover

    run(short_plan(1), sim(), tmp_path / "a", report=False, rrd=False, catalogue=False,
        valve=("V-8", "NG6"))
    (whole,) = (tmp_path / "a").glob("*.mcap")
    sync = tmp_path / "sync"                 # a copy to a share, caught half-way
    sync.mkdir()
    shutil.copy(tmp_path / "a" / "run.json", sync)
    data = whole.read_bytes()
    cut_at = start_of_knock_chunk(whole)
    (sync / whole.name).write_bytes(data[:cut_at])
    recovered = tmp_path / "recovered" / "r.mcap"
    recovered.parent.mkdir()
    recover(sync / whole.name, recovered)

    def knocks():
        with Catalogue(url) as cat:
            return cat.knocks("sim:V-8", None, ["p2v_max_bar"])

    for cut in (recovered, sync):
        cli("catalogue", "ingest", str(cut), "--catalogue", url)
        (k,) = knocks()
        assert k["verdict"] == "INCOMPLETE" and k["p2v_max_bar"] is None, k
        shutil.copy(whole, sync / whole.name)   # the copy completes
        r = cli("catalogue", "ingest", str(sync), "--catalogue", url)
        assert "ingested 1 knock(s)" in r.stdout, r.stdout + r.stderr
        (k,) = knocks()
        assert k["verdict"] in ("PASS", "FAIL") and k["p2v_max_bar"] > 40.0, k
        # the cut-off file again is the same knock: never filed over the whole one
        r = cli("catalogue", "ingest", str(recovered), "--catalogue", url)
        assert "ingested 0 knock(s)" in r.stdout and len(knocks()) == 1, r.stdout
        with Catalogue(url) as cat:         # the next round starts from the cut file
            from analysis.catalogue.schema import metadata

            with cat.engine.begin() as conn:
                for table in ("events", "features", "knocks"):
                    conn.execute(metadata.tables[table].delete())
        (sync / whole.name).write_bytes(data[:cut_at])
    # ... and without run.json beside it (a sync that copies it last): the half file is
    # an unreadable INCOMPLETE entry of its folder's run, replaced when it reads whole
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / whole.name).write_bytes(data[:cut_at])

    def every():
        from analysis.catalogue.schema import metadata

        with Catalogue(url) as cat, cat.engine.connect() as conn:
            t = metadata.tables["knocks"]
            return conn.execute(cat.sa.select(t.c.verdict, t.c.valve_serial, t.c.cause)
                                ).all()

    cli("catalogue", "ingest", str(bare), "--catalogue", url)
    ((verdict, _serial, cause),) = every()
    assert verdict == "INCOMPLETE" and cause.startswith("cannot read the recording"), cause
    shutil.copy(whole, bare / whole.name)
    r = cli("catalogue", "ingest", str(bare), "--catalogue", url)
    assert "ingested 1 knock(s)" in r.stdout, r.stdout + r.stderr
    ((verdict, serial, _cause),) = every()
    assert verdict in ("PASS", "FAIL") and serial == "sim:V-8"
    # the run made up for the unreadable file's folder went with its only knock: the
    # valve's history lists the run that made it, once, and no run of nothing
    with Catalogue(url) as cat:
        runs = cat.runs()
    uid = json.loads((tmp_path / "a" / "run.json").read_text())["run_uid"]
    assert [r["run_uid"] for r in runs] == [uid], runs


def test_a_valves_interlock_trips_are_read_back(url, tmp_path):
    """The catalogue filed every knock's trips, faults and aborts, and nothing read them:
    "how often did valve X trip?" had no answer. `catalogue events` gives them, by valve
    and kind; a kind that can be filed and was not is an empty table, a misspelt one an
    error naming the closest."""
    from drivers.config import FaultConfig
    from tests.rig_helpers import rig_config

    rig = rig_config([FaultConfig("open_wire", start_s=1.0, channel="p2v_bar")])
    r = run(short_plan(2), rig, tmp_path / "a", report=False, rrd=False, catalogue=url,
            valve=("OW-1", "NG6"))
    assert r.outcome == "interlock", r.message
    rows = json.loads(cli("catalogue", "events", "--valve", "sim:OW-1", "--kind",
                          "interlock_trip", "--json", "--catalogue", url).stdout)
    (trip,) = rows
    assert trip["run_uid"] == r.run_uid and trip["case_id"] == "V105_q10"
    assert "open wire" in trip["message"] and "p2v_bar" in trip["message"]
    every = json.loads(cli("catalogue", "events", "--json", "--catalogue", url).stdout)
    assert {e["kind"] for e in every} >= {"interlock_trip", "safe_state"}
    none = cli("catalogue", "events", "--kind", "refused", "--csv", "--catalogue", url)
    assert none.returncode == 0 and none.stdout.splitlines() == [
        "run_uid,run_started_utc,valve_serial,case_id,repetition,kind,t_s,message"]
    bad = cli("catalogue", "events", "--kind", "interlock", "--catalogue", url)
    assert bad.returncode == 2 and "did you mean 'interlock_trip'?" in bad.stderr, bad.stderr


def test_where_honours_the_environment(tmp_path):
    env = {**os.environ, "XDG_DATA_HOME": str(tmp_path / "xdg")}
    env.pop("PRVBENCH_CATALOGUE", None)
    r = cli("catalogue", "where", env=env)
    assert r.stdout.strip() == f"sqlite:///{tmp_path / 'xdg' / 'prvbench' / 'catalogue.sqlite'}"
    env["PRVBENCH_CATALOGUE"] = "postgresql://lab.example/prvbench"
    assert cli("catalogue", "where", env=env).stdout.strip() == \
        "postgresql://lab.example/prvbench"


def test_a_catalogue_from_a_newer_prvbench_is_refused(sqlite_url):
    with Catalogue(sqlite_url) as cat, cat.engine.begin() as conn:
        conn.exec_driver_sql("UPDATE alembic_version SET version_num = '0099'")
    with pytest.raises(CatalogueError, match="schema revision '0099' is newer than this "
                                             "prvbench knows"):
        Catalogue(sqlite_url)


@pytest.mark.slow
def test_only_a_rig_that_measures_a_valve_files_it_under_its_own_serial(tmp_path):
    """The same serial on the simulated rig and on NI hardware: two valves in the
    catalogue, so a simulated knock never enters the real valve's history or drift."""
    import recordings
    from analysis.catalogue import catalogue_serial
    from tests.recording_helpers import rewrite

    r = run(short_plan(1), sim(), tmp_path / "sim", report=False, rrd=False,
            catalogue=False, valve=("R900-7", "NG6"))
    [rec] = r.recordings
    with recordings.open(rec) as f:
        md = dict(f.metadata["prvbench.run"])
    (tmp_path / "ni").mkdir()
    rewrite(rec, tmp_path / "ni" / rec.name, run_metadata={**md, "backend": "nidaqmx",
                                                            "run_uid": "on-the-bench"})
    with Catalogue(f"sqlite:///{tmp_path / 'c.sqlite'}") as cat:
        assert cat.ingest([tmp_path / "sim", tmp_path / "ni"]) == (2, 0, [], [], [])
        assert [k["run_uid"] for k in cat.knocks("R900-7")] == ["on-the-bench"]
        assert [k["run_uid"] for k in cat.knocks("sim:R900-7")] == [r.run_uid]
    assert catalogue_serial("R900-7", "replay") == "replay:R900-7"
    assert catalogue_serial("R900-7", None) == "R900-7"      # an older recording: as is
    assert catalogue_serial("", "sim") == ""
    assert catalogue_serial("LAB:12", "sim") == "sim:LAB:12"   # a colon is no escape
    assert catalogue_serial("sim:LAB:12", "sim") == "sim:LAB:12"


def test_an_unreadable_recording_is_its_knock_under_its_runs_valve_and_said(tmp_path):
    """A simulated run's folder whose first recording is cut off: ingest filed that knock
    (and, being first, the whole run and a new valve) under the *real* serial R900-7, as
    case "?", said nothing and exited 0. Now the run and every knock are under
    sim:R900-7, the damaged knock under the case run.json lists, named on stderr, exit 1;
    with no readable recording at all, run.json's backend files it (an old run.json
    without one: under no valve, never a real one)."""
    r = run(short_plan(2), sim(), tmp_path / "a", report=False, rrd=False,
            catalogue=False, valve=("R900-7", "NG6"))
    first = r.recordings[0]
    data = first.read_bytes()
    first.write_bytes(data[: len(data) // 2])
    url = f"sqlite:///{tmp_path / 'c.sqlite'}"
    rc = cli("catalogue", "ingest", str(tmp_path / "a"), "--catalogue", url)
    assert rc.returncode == 1 and "ingested 2 knock(s)" in rc.stdout
    assert f"warning: {first}: incomplete or damaged MCAP" in rc.stderr, rc.stderr
    assert "no closing magic" in rc.stderr and "INCOMPLETE knock without features" in \
        rc.stderr and "1 recording(s) could not be read (exit 1)" in rc.stderr
    with Catalogue(url) as cat:
        assert [v["serial"] for v in cat.valves()] == ["sim:R900-7"]
        assert [x["valve_serial"] for x in cat.runs()] == ["sim:R900-7"]
        ks = {(k["case_id"], k["repetition"]): k["verdict"] for k in cat.knocks("sim:R900-7")}
        assert ks == {("V105_q10", 1): "INCOMPLETE", ("V105_q10", 2): "PASS"}

    # only unreadable recordings: the run record's backend says what made them
    only = tmp_path / "only"
    only.mkdir()
    shutil.copy(first, only / first.name)
    shutil.copy(tmp_path / "a" / "run.json", only / "run.json")
    record = json.loads((only / "run.json").read_text())
    assert record["backend"] == "sim"
    for name, rec, serials in (("c2", record, ["sim:R900-7"]),
                               ("c3", {k: v for k, v in record.items() if k != "backend"},
                                [])):
        (only / "run.json").write_text(json.dumps(rec))
        with Catalogue(f"sqlite:///{tmp_path / name}.sqlite") as cat:
            added, skipped, bad, _, _ = cat.ingest([only])
            assert (added, skipped, [Path(b[0]).name for b in bad]) == (1, 0, [first.name])
            assert [v["serial"] for v in cat.valves()] == serials
            assert cat.knocks("R900-7") == []
    # an unreadable file the record does not list is not taken for its run's knock
    (only / "run.json").write_text(json.dumps(record))
    (only / first.name).rename(only / "stray.mcap")
    with Catalogue(f"sqlite:///{tmp_path / 'c4'}.sqlite") as cat:
        assert cat.ingest([only]).unreadable[0][0].endswith("stray.mcap")
        assert cat.valves() == [] and [r["run_uid"] for r in cat.runs()] != [
            record["run_uid"]]


@pytest.mark.slow
def test_two_runs_writing_one_catalogue_at_once_lose_nothing(tmp_path):
    url = f"sqlite:///{tmp_path / 'shared.sqlite'}"
    plan = tmp_path / "four.toml"
    plan.write_text(one_case_plan(4, "four", "four knocks"))
    procs = [cli_process("run", str(plan), "--speed", "max",
                         "--no-report", "--out", str(tmp_path / f"r{i}"),
                         "--valve", f"P-{i}", "--catalogue", url,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    verdicts = {}
    for i, p in enumerate(procs):
        out, err = p.communicate(timeout=600)
        # every knock ran: PASS (0) or FAIL (1), each valve judged on its own scatter;
        # never stopped (3) or refused (2)
        assert p.returncode in (0, 1), out + err
        verdicts[f"sim:P-{i}"] = re.search(r"^verdict: (PASS|FAIL)\b", out, re.M).group(1)
        assert f"(valve sim:P-{i})" in out
    with Catalogue(url) as cat:
        runs = cat.runs()
        assert sorted(r["valve_serial"] for r in runs) == ["sim:P-0", "sim:P-1"]
        assert all(r["status"] == "complete" and r["knocks_done"] == 4 for r in runs)
        assert {r["valve_serial"]: r["verdict"] for r in runs} == verdicts
        assert len(cat.knocks("sim:P-0")) == len(cat.knocks("sim:P-1")) == 4


def test_a_file_that_is_not_a_catalogue_is_named_and_left_as_it_was(tmp_path):
    """A damaged SQLite file (or any other file given as the catalogue) ended `prvbench
    catalogue` in a traceback (exit 70); it is an error naming the catalogue (exit 2), the
    file untouched, and a run with it goes on and says the catalogue was not written."""
    bad = tmp_path / "damaged.sqlite"
    good = tmp_path / "good.sqlite"
    with Catalogue(f"sqlite:///{good}"):
        pass
    bad.write_bytes(good.read_bytes()[:100] + b"\xff" * 3000)   # its header, then junk
    for content in (b"garbage\n", bad.read_bytes()):
        bad.write_bytes(content)
        with pytest.raises(CatalogueError, match=r"damaged\.sqlite: cannot be opened"):
            Catalogue(f"sqlite:///{bad}")
        r = cli("catalogue", "runs", "--catalogue", str(bad))
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert f"{bad}: cannot be opened" in r.stderr, r.stderr
        assert bad.read_bytes() == content
    bad.write_bytes(b"garbage\n")
    r = run(short_plan(1), sim(), tmp_path / "out", report=False, rrd=False,
            catalogue=f"sqlite:///{bad}")
    assert r.outcome == "done" and r.catalogue is None
    assert any("catalogue not" in w and "cannot be opened" in w for w in r.warnings), \
        r.warnings
    assert bad.read_bytes() == b"garbage\n"


READ_COMMANDS = (("runs",), ("valves",), ("drift",), ("events",), ("calibrations",),
                 ("knocks", "--valve", "sim:R900-0001"))


def test_a_catalogue_that_is_not_there_is_said_by_every_reading_command(tmp_path):
    """`catalogue runs --catalogue MISSPELT` created an empty catalogue there and answered
    an empty table; `catalogue drift` said "no drift judged", exit 0, so automation gating
    on it passed a typo. A command that only reads refuses a catalogue that is not there
    (exit 2, naming it) and creates nothing; an empty file or another program's SQLite
    file is refused as it is, unchanged; one that adds (ingest) still creates it."""
    import sqlite3

    missing = tmp_path / "no_such_dir" / "cat.sqlite"
    empty = tmp_path / "empty.sqlite"
    empty.write_bytes(b"")
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as conn:
        conn.execute("CREATE TABLE t (x)")
    before = other.read_bytes()
    for command in READ_COMMANDS:
        for path, said in ((missing, f"{missing}: no catalogue there"),
                           (empty, f"{empty}: no catalogue there"),
                           (other, "holds no prvbench catalogue")):
            r = cli("catalogue", *command, "--catalogue", str(path))
            assert r.returncode == 2 and "Traceback" not in r.stderr, (command, r.stderr)
            assert said in r.stderr, (command, r.stderr)
        assert not missing.parent.exists(), command
        assert empty.read_bytes() == b"" and other.read_bytes() == before, command
    with pytest.raises(CatalogueError, match="no catalogue there"):
        Catalogue(f"sqlite:///{missing}", create=False)
    # another database's URL said "ModuleNotFoundError: No module named 'MySQLdb'"
    r = cli("catalogue", "runs", "--catalogue", "mysql://127.0.0.1/cat")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "catalogue mysql://127.0.0.1/cat: not a sqlite:/// or postgresql:// URL" in \
        r.stderr and "ModuleNotFound" not in r.stderr, r.stderr
    Catalogue(f"sqlite:///{missing}").engine.dispose()     # writing creates it
    r = cli("catalogue", "runs", "--catalogue", str(missing))
    assert r.returncode == 0, r.stderr


def test_ingest_of_a_path_that_is_not_there_or_holds_no_recording_is_an_error(tmp_path):
    """`catalogue ingest` of a misspelt path ended in a traceback (exit 70) and of an
    empty folder read "ingested 0 knock(s)", exit 0: as `report` does, each is an error
    naming it (exit 2), before the catalogue is touched."""
    url = tmp_path / "c.sqlite"
    (tmp_path / "empty").mkdir()
    for source, said in ((tmp_path / "no_such_run", "not found: "),
                         (tmp_path / "empty", "no recordings (*.mcap) in ")):
        r = cli("catalogue", "ingest", str(source), "--catalogue", str(url))
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert f"{said}{source}" in r.stderr, r.stderr
        assert not url.exists()


def test_a_run_record_of_another_run_beside_a_recording_lends_it_nothing(tmp_path):
    """A folder holding run B's recording and run A's run.json (files copied together)
    catalogued run B 'complete, PASS' from A's record: a record is a recording's only if
    it is of its run (its run_uid); B is catalogued as its recording says."""
    import shutil

    a = run(short_plan(1), sim(), tmp_path / "A", report=False, rrd=False, catalogue=False)
    b = run(short_plan(1), sim(), tmp_path / "B", report=False, rrd=False, catalogue=False)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(b.recordings[0], mixed)
    shutil.copy(tmp_path / "A" / "run.json", mixed)
    assert json.loads((mixed / "run.json").read_text())["verdict"]["verdict"] == "PASS"
    with Catalogue(f"sqlite:///{tmp_path / 'c.sqlite'}") as cat:
        assert cat.ingest([mixed]).added == 1
        (row,) = cat.runs()
        assert row["run_uid"] == b.run_uid != a.run_uid
        assert row["verdict"] != "PASS" and row["status"] != "complete", row
    with Catalogue(f"sqlite:///{tmp_path / 'whole.sqlite'}") as cat:   # its own: as run
        cat.ingest([tmp_path / "B"])
        (row,) = cat.runs()
        assert (row["run_uid"], row["verdict"], row["status"]) == (b.run_uid, "PASS",
                                                                   "complete")


def test_a_killed_run_leaves_the_catalogue_consistent(tmp_path):
    url = f"sqlite:///{tmp_path / 'k.sqlite'}"
    out = tmp_path / "killed"
    p = cli_process("run", "--speed", "realtime",
                    "--no-report", "--out", str(out), "--valve", "K-1",
                    "--catalogue", url, stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list(out.glob("*.mcap"))) < 2:
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.communicate(timeout=30)
    r = cli("catalogue", "runs", "--json", "--catalogue", url)
    rows = json.loads(r.stdout)
    assert len(rows) == 1 and rows[0]["status"] == "running"
    assert rows[0]["verdict"] == "INCOMPLETE" and "did not finish" in rows[0]["cause"]


def _as_if_running(folder: Path, knocks: int = 0) -> dict:
    """The folder's run.json as its run wrote it before its end (bench.run: after its
    cases before the last, listing the first ``knocks``); returns the record as it
    ended."""
    ended = json.loads((folder / "run.json").read_text())
    keep = ("run_uid", "valve", "plan", "plan_file", "planned", "tolerances", "rig",
            "backend", "started")
    running = {k: ended[k] for k in keep} | {
        "recordings": ended["recordings"][:knocks], "knocks": ended["knocks"][:knocks],
        "outcome": "running", "end": None}
    (folder / "run.json").write_text(json.dumps(running))
    return ended


@pytest.mark.parametrize("the_run_files_it", [True, False])
def test_an_ingest_beside_a_running_run_counts_each_knock_once(url, tmp_path, monkeypatch,
                                                               the_run_files_it):
    """A lab's ingest (a cron job on the share) took the last recording while its run
    wrote it (cut off), and it was whole by the time the ingest analysed it: filed under
    a run made up for its folder ("running" for ever), with the cut file's hash, beside
    the same knock its run then filed (measured: one knock twice, one run that never
    was). A file that cannot be read and changes while it is read is not catalogued,
    said; the next ingest takes it whole. A record that says its run never ended does
    not finish the run's row."""
    import recordings
    from analysis.run_record import NOT_ENDED

    plan = load_plan()
    plan = replace(plan, cases=tuple(replace(c, repetitions=1) for c in plan.cases[:2]))
    r = run(plan, sim(), tmp_path / "a", report=False, rrd=False, catalogue=False)
    share = tmp_path / "share"
    share.mkdir()
    for f in r.recordings:
        shutil.copy(f, share / f.name)
    shutil.copy(tmp_path / "a" / "run.json", share / "run.json")
    ended = _as_if_running(share, knocks=1)          # the second case was going
    last = share / r.recordings[1].name
    data = last.read_bytes()
    last.write_bytes(data[: len(data) // 2])          # taken half-written
    real_open = recordings.open

    def open_then_the_run_ends(path, *a, **kw):
        try:
            return real_open(path, *a, **kw)
        finally:
            if Path(path) == last and len(last.read_bytes()) < len(data):
                last.write_bytes(data)                # the run writes the rest ...
                (share / "run.json").write_text(json.dumps(ended))
                if the_run_files_it:                  # ... and files it, or not yet
                    with Catalogue(url) as other:
                        assert other.ingest([share]).added == 2

    monkeypatch.setattr(recordings, "open", open_then_the_run_ends)
    with Catalogue(url) as cat:
        got = cat.ingest([share])
        assert got.changing == [str(last)] and got.unreadable == []
        assert got.added == (0 if the_run_files_it else 1)
    monkeypatch.setattr(recordings, "open", real_open)
    rc = cli("catalogue", "ingest", str(share), "--catalogue", url)   # the next one
    assert rc.returncode == 0, rc.stdout + rc.stderr
    with Catalogue(url) as cat:
        runs, knocks = cat.runs(), cat.knocks("sim:R900-0001")
    assert [x["run_uid"] for x in runs] == [ended["run_uid"]], runs
    assert runs[0]["status"] == "complete" and runs[0]["verdict"] == "PASS"
    assert [(k["case_id"], k["verdict"]) for k in knocks] == [("V105_q10", "PASS"),
                                                               ("V250_q10", "PASS")]
    # a record read before the run's end, ingested (with a copy of a knock in other
    # bytes: the run's row is looked up) after the run filed its end: the row keeps
    # the end its run filed, and the ingest says the record never ended
    from recordings.convert import convert

    _as_if_running(share, knocks=1)
    convert(last, share / "copy.mcap", "f32delta")
    with Catalogue(url) as cat:
        got = cat.ingest([share])
        assert got.added == 0 and got.skipped == 3      # the copy is the same knock
        assert got.damaged_records == [(str(share / "run.json"), NOT_ENDED)]
        (row,) = cat.runs()
    assert row["status"] == "complete" and row["verdict"] == "PASS", row


# -- drift and wear -----------------------------------------------------------------------
def _series(url: str, base: Path, serial: str, factors: list[float],
            oil_degc: list[float] | None = None, twins: list | None = None) -> None:
    plan = short_plan(1)
    for i, f in enumerate(factors):
        oil = {} if oil_degc is None else {"oil_temp_degc": oil_degc[i],
                                           "oil_warming_degc_per_min": 0.0}
        rig = sim(valve_serial=serial, true_parameters={"prv.r_d": f}, **oil)
        r = run(plan, rig, base / f"{serial}_{i}", report=False, rrd=False, catalogue=url,
                valve=(serial, "NG6 3-way PRV"), params=None if twins is None else twins[i])
        assert r.outcome == "done", r.message


# The series takes ~11 s: its three tests go to one xdist worker (--dist loadgroup in
# pyproject), so the series is run once, not once per worker that draws one of them.
WEAR_GROUP = pytest.mark.xdist_group("wear_catalogue")


@pytest.fixture(scope="module")
def wear_catalogue(tmp_path_factory):
    """A worn valve (damping orifice opening up: r_d falls 3 % a run after run 6) and a
    valve that does not change over 20 runs, on the simulated rig."""
    base = tmp_path_factory.mktemp("wear")
    url = f"sqlite:///{base / 'wear.sqlite'}"
    _series(url, base, "WORN-1", [1.0] * 6 + [1.0 - 0.03 * k for k in range(1, 7)])
    _series(url, base, "STEADY-1", [1.0] * 20)
    # unchanged, each run in oil of its own temperature inside the plan's 40 +- 4 C
    _series(url, base, "WARM-1", [1.0] * 12, list(WARM_OIL_DEGC))
    # unchanged, judged against another twin from its 7th run (a calibrated --params)
    from sim import load_parameters

    shipped = load_parameters()
    recal = shipped.with_values("fitted", fluid__K=shipped.si("fluid.K") * 0.8)
    _series(url, base, "RECAL-1", [1.0] * 12, twins=[shipped] * 6 + [recal] * 6)
    return url


# a baseline in a warm week, then colder mornings (a cooler set lower, or winter)
WARM_OIL_DEGC = (42.0, 41.5, 42.0, 42.5, 41.8, 38.0, 37.5, 38.5, 37.0, 38.0, 37.5, 38.0)


@pytest.mark.slow
@WEAR_GROUP
def test_a_new_twin_parameter_set_starts_a_new_baseline_not_an_alarm(wear_catalogue):
    """The charts hold errors against the twin: runs judged against another parameter set
    are another reference. Charted over all twelve runs the shift alarms."""
    from analysis.catalogue.drift import SIGMA_FLOOR, chart

    with Catalogue(wear_catalogue) as cat:
        rows = cat.knocks("sim:RECAL-1", value="error")
        signals, charts = drift(cat, "sim:RECAL-1")
    hashes = [r["twin_hash"] for r in rows]
    assert len(set(hashes)) == 2 and None not in hashes and hashes[6:] == [hashes[-1]] * 6
    assert not signals                     # six runs on the new twin: five its baseline
    key = ("sim:RECAL-1", "V105_q10", "p2v_max_bar")
    assert charts[key]["runs"] == list(dict.fromkeys(r["run_uid"] for r in rows[6:]))
    err = np.array([r["p2v_max_bar"] for r in rows])
    _, _, hits = chart(err, 5, SIGMA_FLOOR["p2v_max_bar"])
    assert hits, err                       # one chart over both twins: an alarm


@pytest.mark.slow
@WEAR_GROUP
def test_oil_warmer_or_colder_inside_the_band_is_not_wear(wear_catalogue):
    """The charts hold each feature's error against the twin in the knock's own oil: the
    measured values move with the oil (their chart would call it wear), the errors do
    not."""
    from analysis.catalogue.drift import SIGMA_FLOOR, chart, series

    with Catalogue(wear_catalogue) as cat:
        signals, charts = drift(cat, "sim:WARM-1")
        measured = series(cat, "sim:WARM-1", value="measured")
    assert len([k for k in charts if k[0] == "sim:WARM-1"]) == 5 and not signals, signals
    # each knock keeps the oil it was fired in (its tank sensor: within 0.5 K)
    from analysis.catalogue.store import OIL_FEATURE

    with Catalogue(wear_catalogue) as cat:
        oil = [r[OIL_FEATURE] for r in cat.knocks("sim:WARM-1", names=(OIL_FEATURE,))]
    assert oil == pytest.approx(list(WARM_OIL_DEGC), abs=0.55)
    peak = np.array([v for _, v in measured[("V105_q10", "p2v_max_bar")]])
    assert np.ptp(peak) > 3.0                 # bar: the oil moved the valve's peak
    _, _, hits = chart(peak, 5, SIGMA_FLOOR["p2v_max_bar"])
    assert hits                               # and a chart of it would call that wear


@pytest.mark.slow
@WEAR_GROUP
def test_drift_flags_a_worn_valve_soon_after_the_change(wear_catalogue):
    with Catalogue(wear_catalogue) as cat:
        signals, _charts = drift(cat, "sim:WORN-1")
    assert signals, "the worn valve was not flagged"
    first = min(s.run_index for s in signals)
    assert 7 <= first <= 9                    # within 3 runs of the change (run 7)
    assert "p2v_max_bar" in {s.feature for s in signals}


@pytest.mark.slow
@WEAR_GROUP
def test_drift_does_not_flag_an_unchanged_valve(wear_catalogue):
    with Catalogue(wear_catalogue) as cat:
        signals, charts = drift(cat, "sim:STEADY-1")
    steady = [k for k in charts if k[0] == "sim:STEADY-1"]
    assert len(steady) == 5 and not signals   # 5 charts x 15 tested runs: no false alarm


@pytest.mark.slow
@WEAR_GROUP
def test_cli_drift_exits_1_and_names_the_run(wear_catalogue):
    r = cli("catalogue", "drift", "--catalogue", wear_catalogue)
    assert r.returncode == 1 and "DRIFT sim:WORN-1 V105_q10 p2v_max_bar (measured - twin)" \
        in r.stdout
    assert "STEADY-1" not in r.stdout
    r = cli("catalogue", "valves", "--json", "--catalogue", wear_catalogue)
    flags = {v["serial"]: v["drift"] for v in json.loads(r.stdout)}
    assert flags == {"sim:WORN-1": "DRIFT", "sim:STEADY-1": "no", "sim:WARM-1": "no",
                     "sim:RECAL-1": "no"}


def _start_with_twin(url: str, k: int, barrier, results) -> None:
    from analysis.catalogue import RunInfo
    from sim import load_parameters

    p = load_parameters()
    with Catalogue(url) as cat:
        barrier.wait()
        try:
            run_id = cat.start_run(RunInfo(f"race-{k}", "fig4", "rig", "op", "sim:P-0",
                                           "t", "v", time.time()))   # one valve, too
            cat.set_twin_parameters(run_id, p.origin, p.to_table())
            results.put("ok")
        except Exception as e:       # what the run would have turned into a warning
            results.put(f"{type(e).__name__}: {e}")


def test_runs_starting_at_once_record_the_same_twin_set_both(tmp_path):
    """Two runs of one valve enter the catalogue with the same twin parameter set at the
    same moment: a look-then-insert lost the second run's catalogue to an IntegrityError
    (9 of 10 trials before the inserts did nothing on a conflict)."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    for trial in range(4):
        url = f"sqlite:///{tmp_path / f'race{trial}.sqlite'}"
        Catalogue(url).engine.dispose()       # the schema first, as a first run makes it
        barrier, results = ctx.Barrier(2), ctx.Queue()
        procs = [ctx.Process(target=_start_with_twin, args=(url, k, barrier, results))
                 for k in range(2)]
        for p in procs:
            p.start()
        for p in procs:
            p.join(60)
        assert [results.get(timeout=5) for _ in procs] == ["ok", "ok"], trial
        with Catalogue(url) as cat:
            hashes = {r["twin_parameters_hash"] for r in cat.runs()}
            assert [v["serial"] for v in cat.valves()] == ["sim:P-0"]
        assert len(hashes) == 1 and None not in hashes
