"""The run catalogue: every run, knock, feature and event, kept across runs.

SQLite by default (a file in the user's data folder), PostgreSQL for a lab's shared
catalogue (``postgresql://...``, extra ``prvbench[postgres]``: psycopg 3), one schema for
both (SQLAlchemy 2 Core), migrated by Alembic. Writes are transactions: a run is
inserted as "running" when it starts and completed when it ends, so a killed run stays
listed as incomplete and never half-written; SQLite runs in WAL mode with a busy
timeout, so two `prvbench run` processes can write one catalogue at once.
A recording is identified by its content hash: ingesting it twice adds nothing.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import uuid
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from prvbench.errors import PrvbenchError
from prvbench.files import file_hash

ENV = "PRVBENCH_CATALOGUE"
FILE_NAME = "catalogue.sqlite"
# the oil the knock was fired in (analysis.conditions), a row of the features table
OIL_FEATURE = "conditions.oil_temp_degc"
HEADLINE = ("p2v_max_bar", "p2e_bar", "settled_s", "t_x_zero_s", "relief_span_s")


def _insert(conn):
    """The dialect's INSERT, which can do nothing on a conflict (SQLite, PostgreSQL)."""
    if conn.dialect.name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    else:
        from sqlalchemy.dialects.sqlite import insert
    return insert


class CatalogueError(PrvbenchError):
    """The catalogue cannot be opened, is from a newer prvbench, or a query is wrong."""


def data_dir() -> Path:
    """The user's data folder for prvbench (XDG_DATA_HOME honoured)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "prvbench"


def default_url() -> str:
    """``--catalogue`` default: PRVBENCH_CATALOGUE, else the SQLite file in data_dir()."""
    env = os.environ.get(ENV)
    if env:
        return env if "://" in env else f"sqlite:///{Path(env).expanduser().resolve()}"
    return f"sqlite:///{data_dir() / FILE_NAME}"


def _num(v: Any) -> float | None:
    """Finite floats only (SQLite cannot hold NaN)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


class Ingested(NamedTuple):
    added: int
    skipped: int              # already in the catalogue
    unreadable: list[tuple[str, str]]    # (file, why): catalogued INCOMPLETE, no features
    # (run record, why): a run.json damaged since its run wrote it, or of a run that
    # never ended; that run is catalogued INCOMPLETE (how it ended is not known)
    damaged_records: list[tuple[str, str]]
    # files that could not be read and had changed by the time they were catalogued (a
    # run still writing them): not catalogued; ingested whole next time
    changing: list[str]


@dataclass
class RunInfo:
    """What the catalogue keeps of a run (from bench.run or a run.json)."""

    run_uid: str
    plan: str = ""
    rig: str = ""
    operator: str = ""
    valve_serial: str = ""
    valve_type: str = ""
    software_version: str = ""
    started: float | None = None
    ended: float | None = None
    verdict: str | None = None
    cause: str = ""
    knocks_done: int | None = None
    knocks_planned: int | None = None
    out_dir: str = ""


class Catalogue:
    def __init__(self, url: str | None = None, create: bool = True):
        """``create=False`` (the commands that only read) refuses a catalogue that is not
        there, so a mistyped path is said, not created and answered "no runs"."""
        try:
            import sqlalchemy as sa
        except ImportError:
            raise CatalogueError("the catalogue needs SQLAlchemy: pip install prvbench") \
                from None
        self.url = url or default_url()
        self.sa = sa
        kw: dict[str, Any] = {}
        if self.url.startswith("sqlite"):
            path = self.url.split("///", 1)[-1]
            if path and path != ":memory:":
                if not create and (not Path(path).is_file() or not Path(path).stat().st_size):
                    raise CatalogueError(self._missing(path))
                try:
                    Path(path).parent.mkdir(parents=True, exist_ok=True)
                except OSError as e:
                    raise CatalogueError(f"{path}: cannot create the catalogue's folder "
                                         f"({e.strerror})") from None
            kw["connect_args"] = {"timeout": 60}
        elif self.url.startswith(("postgresql", "postgres")):
            if self.url.startswith("postgresql://") or self.url.startswith("postgres://"):
                self.url = "postgresql+psycopg://" + self.url.split("://", 1)[1]
            try:
                import psycopg  # noqa: F401
            except ImportError:
                raise CatalogueError("a postgresql:// catalogue needs psycopg 3: pip install "
                                     "'prvbench[postgres]'") from None
        else:     # another database's URL ended in its missing driver's traceback
            raise CatalogueError(f"catalogue {self.url}: not a sqlite:/// or postgresql:// "
                                 "URL (the catalogue is kept in SQLite or PostgreSQL) nor a "
                                 "file path")
        try:
            self.engine = sa.create_engine(self.url, future=True, **kw)
        except Exception as e:
            raise CatalogueError(f"catalogue {self.url}: {type(e).__name__}: {e}") from None
        if self.engine.dialect.name == "sqlite":
            @sa.event.listens_for(self.engine, "connect")
            def _pragmas(dbapi_conn, _record):   # WAL: concurrent readers and a writer
                cur = dbapi_conn.cursor()
                if create:      # persistent in the file: one we only read is left as it is
                    cur.execute("PRAGMA journal_mode=WAL")
                cur.execute("PRAGMA busy_timeout=60000")
                cur.execute("PRAGMA foreign_keys=ON")
                cur.close()
        self.migrate(create)

    def _missing(self, where: str) -> str:
        return (f"{where}: no catalogue there (nothing was created): a run catalogues "
                "itself, `prvbench catalogue ingest` adds recordings; `prvbench catalogue "
                "where` prints the default one")

    # -- schema ---------------------------------------------------------------------
    def _alembic(self):
        from alembic.config import Config

        cfg = Config()
        cfg.set_main_option("script_location", str(Path(__file__).parent / "migrations"))
        return cfg

    def migrate(self, create: bool = True) -> None:
        """Bring the schema to this prvbench's head; refuse a newer one, and (unless
        ``create``) a database that holds no catalogue."""
        from alembic import command
        from alembic.runtime.migration import MigrationContext
        from alembic.script import ScriptDirectory

        cfg = self._alembic()
        script = ScriptDirectory.from_config(cfg)
        head = script.get_current_head()
        for attempt in range(5):      # two processes may create it at the same moment
            try:
                with self.engine.begin() as conn:
                    current = MigrationContext.configure(conn).get_current_revision()
                    if current is not None and current not in {
                            r.revision for r in script.walk_revisions()}:
                        raise CatalogueError(
                            f"catalogue {self.display_url}: schema revision {current!r} is "
                            f"newer than this prvbench knows (head {head!r}): upgrade "
                            "prvbench to use it; nothing was changed")
                    if current is None and not create:
                        raise CatalogueError(self._missing(f"catalogue {self.display_url}")
                                             if not self.sa.inspect(conn).get_table_names()
                                             else f"catalogue {self.display_url}: holds no "
                                             "prvbench catalogue; nothing was changed")
                    if current != head:
                        cfg.attributes["connection"] = conn
                        command.upgrade(cfg, "head")
                return
            except CatalogueError:
                raise
            except self.sa.exc.OperationalError as e:
                if attempt == 4:
                    raise CatalogueError(f"catalogue {self.display_url}: {e.orig}") from None
                time.sleep(0.2 * (attempt + 1))
            except self.sa.exc.IntegrityError:
                time.sleep(0.2 * (attempt + 1))     # the other process created it
            except self.sa.exc.DatabaseError as e:  # a damaged file, or not a database
                raise CatalogueError(f"catalogue {self.display_url}: cannot be opened "
                                     f"({e.orig}): a damaged file or not a catalogue; "
                                     "nothing was changed") from None

    @property
    def display_url(self) -> str:
        return self.engine.url.render_as_string(hide_password=True)

    def schema_version(self) -> int:
        from analysis.catalogue.schema import meta

        with self.engine.connect() as conn:
            v = conn.execute(self.sa.select(meta.c.value).where(
                meta.c.key == "schema_version")).scalar()
        return int(v or 0)

    # -- writing --------------------------------------------------------------------
    def _valve(self, conn, serial: str, valve_type: str, when: float) -> None:
        from analysis.catalogue.schema import valves

        if not serial:
            return
        # two runs of one valve starting at once: the second does nothing
        conn.execute(_insert(conn)(valves).values(
            serial=serial, valve_type=valve_type or "unknown", first_seen=when)
            .on_conflict_do_nothing(index_elements=["serial"]))

    def _twin(self, conn, origin: str, table: list | None) -> str | None:
        from analysis.catalogue.schema import twin_parameters

        if not table:
            return None
        h = hashlib.sha256(json.dumps(table, sort_keys=True).encode()).hexdigest()[:32]
        # two runs starting at once insert the same set: the second does nothing (a
        # look-then-insert raced: the second run's catalogue was lost to an IntegrityError)
        conn.execute(_insert(conn)(twin_parameters).values(hash=h, origin=origin,
                                                           content=table)
                     .on_conflict_do_nothing(index_elements=["hash"]))
        return h

    def start_run(self, info: RunInfo) -> int:
        """Insert the run as "running" (a killed run stays listed as incomplete)."""
        from analysis.catalogue.schema import runs

        with self.engine.begin() as conn:
            self._valve(conn, info.valve_serial, info.valve_type, info.started or time.time())
            row = conn.execute(self.sa.select(runs.c.id).where(
                runs.c.run_uid == info.run_uid)).first()
            if row is not None:
                return int(row[0])
            res = conn.execute(runs.insert().values(
                run_uid=info.run_uid, plan=info.plan, rig=info.rig, operator=info.operator,
                valve_serial=info.valve_serial or None,
                software_version=info.software_version, started=info.started,
                status="running", out_dir=info.out_dir,
                knocks_planned=info.knocks_planned))
            return int(res.inserted_primary_key[0])

    def finish_run(self, run_id: int, info: RunInfo) -> None:
        from analysis.catalogue.schema import runs

        with self.engine.begin() as conn:
            conn.execute(runs.update().where(runs.c.id == run_id).values(
                status="complete", ended=info.ended, verdict=info.verdict,
                cause=info.cause, knocks_done=info.knocks_done,
                knocks_planned=info.knocks_planned))

    def add_knock(self, run_id: int, analysis, started: float | None = None,
                  valve_serial: str = "", digest: str | None = None) -> bool:
        """One analysed recording (analysis.knock.KnockAnalysis); False if its knock is
        already in the catalogue: its content, or its run's case and repetition (a copy
        made by ``recordings convert`` has other bytes and is the same knock; a valve's
        history and drift charts must count it once); the whole knock replaces an
        INCOMPLETE entry a cut-off file of it left (``recordings recover``'s copy, or
        a copy ingested while it was still written). A knock with a problem (a clipped
        signal, a window or twin trace cut short, ...) keeps its verdict and cause but
        not its features: they are not measurements, and drift and history must not
        read them as such."""
        from analysis.catalogue.schema import events, features, knocks
        from analysis.verdict import UNREADABLE, Verdict

        digest = digest or analysis.sha256 or file_hash(analysis.path)
        j = analysis.judgement
        sa = self.sa
        path = str(Path(analysis.path).resolve())
        with self.engine.begin() as conn:
            if conn.execute(sa.select(knocks.c.id).where(
                    knocks.c.recording_hash == digest)).first() is not None:
                return False
            # a knock is its run's case and repetition, whatever file holds it (a file
            # that does not say which run and knock it is, from before run ids, has only
            # its content: its folder's "run" may hold two runs' files)
            same: list = []          # (id, verdict, cause) of entries of this knock
            if getattr(analysis, "run_uid", "") and analysis.case_id and \
                    int(analysis.repetition) > 0:
                same = conn.execute(sa.select(knocks.c.id, knocks.c.verdict, knocks.c.cause)
                                    .where(knocks.c.run_id == run_id,
                                           knocks.c.case_id == analysis.case_id,
                                           knocks.c.repetition == int(analysis.repetition))
                                    ).all()
            # ... and the file at this path, read before it was whole (a copy caught
            # half-way, no run.json beside it: filed under a run of its folder): an entry
            # of a file that could not be read records no knock
            readable = not any(p.startswith(UNREADABLE) for p in analysis.problems)
            if readable:
                same += conn.execute(sa.select(knocks.c.id, knocks.c.verdict, knocks.c.cause)
                                     .where(knocks.c.recording_path == path,
                                            knocks.c.verdict == Verdict.INCOMPLETE.value,
                                            knocks.c.cause.like(f"{UNREADABLE}%"))).all()
                same = list({row[0]: row for row in same}.values())
            if same:
                # the whole knock replaces what a cut-off file of it left (recovered, or
                # copied while it was written: INCOMPLETE, no features), and a file that
                # reads replaces the entry of its unreadable earlier self; any other
                # second copy is not filed
                unread = all((c or "").startswith(UNREADABLE) for _i, _v, c in same)
                better = j.verdict is not Verdict.INCOMPLETE or (readable and unread)
                if not better or any(v != Verdict.INCOMPLETE.value for _i, v, _c in same):
                    return False
                gone = [kid for kid, _v, _c in same]
                their_runs = {r[0] for r in conn.execute(
                    sa.select(knocks.c.run_id).where(knocks.c.id.in_(gone)))}
                conn.execute(features.delete().where(features.c.knock_id.in_(gone)))
                conn.execute(events.delete().where(events.c.knock_id.in_(gone)))
                conn.execute(knocks.delete().where(knocks.c.id.in_(gone)))
                self._drop_made_up_runs(conn, their_runs - {run_id})
            res = conn.execute(knocks.insert().values(
                run_id=run_id, recording_path=path,
                recording_hash=digest, valve_serial=valve_serial or None,
                case_id=analysis.case_id or "?", repetition=int(analysis.repetition),
                started=started, verdict=j.verdict.value, cause=j.cause,
                metrics=json.loads(json.dumps(analysis.metrics, default=_num),
                                   parse_constant=lambda _c: None)))
            kid = int(res.inserted_primary_key[0])
            rows = [{"knock_id": kid, "name": name, "measured": _num(v),
                     "twin": _num(analysis.twin_features.get(name)),
                     "error": _num(analysis.feature_errors.get(name, {}).get("error"))}
                    for name, v in analysis.features.items()]
            pred = getattr(analysis, "prediction", {}) or {}
            if "predicted_p2v_max_bar" in pred:      # the predictive interlock's error
                rows.append({"knock_id": kid, "name": "prediction.p2v_max_bar",
                             "measured": _num(pred.get("measured_p2v_max_bar")),
                             "twin": _num(pred.get("predicted_p2v_max_bar")),
                             "error": _num(pred.get("error_bar"))})
            # a knock with a problem keeps no features (not measurements of the valve);
            # the oil it was fired in stays (an oil out of band is such a problem)
            keep = [] if analysis.problems else rows
            if getattr(analysis, "oil_temp_degc", None) is not None:
                keep = [*keep, {"knock_id": kid, "name": OIL_FEATURE,
                                "measured": _num(analysis.oil_temp_degc), "twin": None,
                                "error": None}]
            if keep:
                conn.execute(features.insert(), keep)
            ev = [{"run_id": run_id, "knock_id": kid, "kind": e["kind"],
                   "t_s": _num(e.get("t_s")), "message": e.get("message", "")}
                  for e in analysis.events]
            if ev:
                conn.execute(events.insert(), ev)
        return True

    def add_calibration(self, valve_serial: str, res, recordings: list[str], base) -> None:
        """One calibration (analysis.calibrate.CalibrationResult): a row per fitted
        parameter, its value and 95 % interval in the unit of the parameter file
        ``base`` (the fit works in SI: prv.V_A was filed as 4.8e-06 "cm3")."""
        from analysis.catalogue.schema import calibrations
        from sim.units import from_si

        now = time.time()
        rows = []
        for n in res.names:
            u = base[n].unit
            rows.append({"valve_serial": valve_serial or None, "created": now,
                         "recordings": list(recordings), "parameter": n,
                         "value": float(from_si(res.values[n], u)),
                         "ci95": _num(from_si(res.ci95[n], u)),
                         "unit": u, "explained": bool(res.explained)})
        with self.engine.begin() as conn:
            conn.execute(calibrations.insert(), rows)

    def calibrations(self, valve: str | None = None) -> list[dict]:
        """The calibrations filed (``prvbench calibrate --catalogue``), oldest first: a
        row per fitted parameter, in its parameter file's unit."""
        from analysis.catalogue.schema import calibrations

        q = self.sa.select(calibrations).order_by(calibrations.c.created, calibrations.c.id)
        if valve:
            q = q.where(calibrations.c.valve_serial == valve)
        with self.engine.connect() as conn:
            return [dict(r._mapping) for r in conn.execute(q)]

    def events(self, valve: str | None = None, kind: str | None = None) -> list[dict]:
        """The notable events filed with the knocks (interlock trips, faults, aborts,
        refusals, sensor warnings: analysis.knock.NOTABLE_EVENTS), oldest run first:
        run, case, repetition, kind, time in the recording and message."""
        from analysis.catalogue.schema import events, knocks, runs

        sa = self.sa
        q = (sa.select(runs.c.run_uid, runs.c.started.label("run_started"),
                       runs.c.valve_serial, knocks.c.case_id, knocks.c.repetition,
                       events.c.kind, events.c.t_s, events.c.message)
             .join(runs, runs.c.id == events.c.run_id)
             .join(knocks, knocks.c.id == events.c.knock_id, isouter=True)
             .order_by(runs.c.started, runs.c.id, events.c.id))
        if valve:
            q = q.where(runs.c.valve_serial == valve)
        if kind:
            q = q.where(events.c.kind == kind)
        with self.engine.connect() as conn:
            return [dict(r._mapping) for r in conn.execute(q)]

    def valves_with_calibrations(self) -> list[str]:
        from analysis.catalogue.schema import calibrations

        with self.engine.connect() as conn:
            return sorted(s for (s,) in conn.execute(
                self.sa.select(calibrations.c.valve_serial).distinct()) if s)

    # -- ingesting recordings -------------------------------------------------------
    def _drop_made_up_runs(self, conn, run_ids: set[int]) -> None:
        """The runs of ``run_ids`` that ingest made up for a folder (a file that could not
        say its run: ``folder-...``) and that hold no knock any more: their file, read
        whole, is filed under its own run, and a run of nothing listed beside it would
        be a run that never happened in the valve's history."""
        from analysis.catalogue.schema import events, knocks, runs

        sa = self.sa
        for rid in run_ids:
            made_up = conn.execute(sa.select(runs.c.id).where(
                runs.c.id == rid, runs.c.run_uid.like(f"{FOLDER_RUN_PREFIX}%"))).first()
            empty = conn.execute(sa.select(knocks.c.id).where(knocks.c.run_id == rid)
                                 ).first() is None
            if made_up is not None and empty:
                conn.execute(events.delete().where(events.c.run_id == rid))
                conn.execute(runs.delete().where(runs.c.id == rid))

    def ingest(self, sources: Iterable[str | Path]) -> Ingested:
        """Recordings (files or run folders) into the catalogue; idempotent.

        A recording that cannot be read is catalogued as the INCOMPLETE knock it is,
        without features, under the case and repetition its run record lists, and filed
        under its run's valve (the serial a readable recording of the run, or the run
        record with its backend, gives; none if neither does), so a simulated run's
        damaged file never joins a real valve's history. Each is listed in ``unreadable``
        (file, why); a run record damaged since its run wrote it (it does not read, or
        says no end) in ``damaged_records``, and its run is catalogued INCOMPLETE."""
        from analysis.knock import analyse
        from analysis.report import collect
        from analysis.run_record import NOT_ENDED, listed_knocks, read_run_records, resolved
        from recordings import RecordingError
        from recordings import open as open_recording
        from recordings.schemas import RUN_METADATA, TWIN_PARAMETERS_METADATA

        added = skipped = 0
        unreadable: list[tuple[str, str]] = []
        damaged: list[tuple[str, str]] = []
        changing: list[str] = []
        runs_by_uid: dict[str, int] = {}
        folders: dict[Path, tuple] = {}    # each folder's record, read once
        for src in sources:
            folder = Path(src) if Path(src).is_dir() else Path(src).parent
            if (key := resolved(folder)) not in folders:
                got = read_run_records([folder])
                found = next(iter(got.found), None)
                record = None if found is None else found[1]
                for path, why in got.damaged:
                    damaged.append((str(path), why))
                    if why == NOT_ENDED:
                        # a run still going, or killed: its row stays (or is made)
                        # "running", INCOMPLETE; never "complete" from this record, nor
                        # over the end its run itself catalogued meanwhile
                        continue
                    # how the run ended is not known: never a verdict the record no
                    # longer vouches for (its readable fields, knocks and plan, still count)
                    record = {**(record or {}), "verdict": {
                        "verdict": "INCOMPLETE", "cause": f"{path}: {why}: how the run "
                                                          "ended is not known"}}
                folders[key] = found, record
            found, record = folders[key]
            listed = listed_knocks(found)
            todo = []
            for path in collect([src]):
                digest = file_hash(path)
                if self._has(digest):
                    skipped += 1
                    continue
                try:
                    with open_recording(path) as rec:
                        md = rec.metadata.get(RUN_METADATA, {})
                        tw = rec.metadata.get(TWIN_PARAMETERS_METADATA, {})
                        start = rec.start_time_ns / 1e9
                    todo.append((path, digest, md, tw, start, None))
                except RecordingError as e:
                    todo.append((path, digest, {}, {}, None, str(e)))
            # the readable first: a run's row and its valve come from a recording that
            # says what made it, never from a file that cannot be read
            for path, digest, md, tw, start, why in sorted(todo, key=lambda t: t[5] is not None):
                # an unreadable file the record does not list is not known to be its run's
                # (a folder may hold several runs): a run of its own folder, no valve; a
                # readable one is the record's only if it is of the record's run (a run.json
                # of another run beside it lent that run's verdict)
                uid = str(md.get("run_uid") or "")
                of = str((record or {}).get("run_uid") or "")    # none: a damaged record's
                mine = (not uid or not of or of == uid) if why is None else \
                    (not listed or resolved(path) in listed)
                if why is not None and _changed(path, digest):
                    changing.append(str(path))
                    continue
                info = _run_info(md, record if mine else None, path)
                if info.run_uid not in runs_by_uid:
                    runs_by_uid[info.run_uid] = self._ingested_run(info, tw)
                run_id = runs_by_uid[info.run_uid]
                a = analyse(path, md.get("tolerances") or None)
                serial = info.valve_serial
                if why is not None:
                    unreadable.append((str(path), why))
                    serial = self._run_serial(run_id)
                    if not a.case_id and resolved(path) in listed:
                        a.case_id, a.repetition = listed[resolved(path)]
                if self.add_knock(run_id, a, start, serial, digest):
                    added += 1
                else:
                    skipped += 1
        return Ingested(added, skipped, unreadable, damaged, changing)

    def _run_serial(self, run_id: int) -> str:
        from analysis.catalogue.schema import runs

        with self.engine.connect() as conn:
            row = conn.execute(self.sa.select(runs.c.valve_serial).where(
                runs.c.id == run_id)).first()
        return (row[0] or "") if row is not None else ""

    def _has(self, digest: str) -> bool:
        from analysis.catalogue.schema import knocks

        with self.engine.connect() as conn:
            return conn.execute(self.sa.select(knocks.c.id).where(
                knocks.c.recording_hash == digest)).first() is not None

    def set_twin_parameters(self, run_id: int, origin: str, table: list | None) -> None:
        """The twin parameter set a run is judged against (by content hash)."""
        from analysis.catalogue.schema import runs

        with self.engine.begin() as conn:
            conn.execute(runs.update().where(runs.c.id == run_id).values(
                twin_parameters_hash=self._twin(conn, origin, table)))

    def _ingested_run(self, info: RunInfo, tw: dict) -> int:
        from analysis.catalogue.schema import runs

        run_id = self.start_run(info)
        with self.engine.begin() as conn:
            h = self._twin(conn, str(tw.get("origin", "")), tw.get("parameters"))
            values = {"twin_parameters_hash": h}
            if info.verdict is not None:     # a run record says how the run ended
                values.update(status="complete", ended=info.ended, verdict=info.verdict,
                              cause=info.cause, knocks_done=info.knocks_done)
            conn.execute(runs.update().where(runs.c.id == run_id).values(**values))
        return run_id

    # -- queries --------------------------------------------------------------------
    def runs(self, valve: str | None = None, since: float | None = None) -> list[dict]:
        from analysis.catalogue.schema import runs

        q = self.sa.select(runs).order_by(runs.c.started, runs.c.id)
        if valve:
            q = q.where(runs.c.valve_serial == valve)
        if since is not None:
            q = q.where(runs.c.started >= since)
        with self.engine.connect() as conn:
            out = [dict(r._mapping) for r in conn.execute(q)]
        for r in out:       # never-finished runs read as what they are
            if r["status"] != "complete":
                r["verdict"] = r["verdict"] or "INCOMPLETE"
                r["cause"] = r["cause"] or "the run did not finish (killed or crashed)"
        return out

    def knocks(self, valve: str, case: str | None = None,
               names: Iterable[str] | None = None, value: str = "measured") -> list[dict]:
        """One row per knock of ``valve``: run, case, repetition, verdict and the chosen
        features (default: the headline ones), ``value``: measured, twin or error
        (measured - twin); ``twin_hash``: the run's twin parameter set."""
        from analysis.catalogue.schema import features, knocks, runs

        names = tuple(names or HEADLINE)
        sa = self.sa
        q = (sa.select(knocks.c.id, runs.c.run_uid, runs.c.started.label("run_started"),
                       knocks.c.case_id, knocks.c.repetition, knocks.c.verdict,
                       knocks.c.recording_path,
                       runs.c.twin_parameters_hash.label("twin_hash"))
             .join(runs, runs.c.id == knocks.c.run_id)
             .where(knocks.c.valve_serial == valve)
             .order_by(knocks.c.started, knocks.c.id))
        if case:
            q = q.where(knocks.c.case_id == case)
        with self.engine.connect() as conn:
            rows = [dict(r._mapping) for r in conn.execute(q)]
            if not rows:
                return []
            ids = [r["id"] for r in rows]
            vals: dict[int, dict[str, float | None]] = {}
            fq = sa.select(features.c.knock_id, features.c.name,
                           features.c[value]).where(
                features.c.name.in_(names))
            fq = fq.where(features.c.knock_id.in_(ids)) if len(ids) < 5000 else fq.join(
                knocks, knocks.c.id == features.c.knock_id).where(
                    knocks.c.valve_serial == valve)
            for kid, name, v in conn.execute(fq):
                vals.setdefault(kid, {})[name] = v
        for r in rows:
            f = vals.get(r.pop("id"), {})
            for n in names:
                r[n] = f.get(n)
        return rows

    def names_of(self, valve: str) -> tuple[list[str], list[str]]:
        """The case ids and the feature names ``valve``'s knocks have, sorted: what a
        query of its knocks can name."""
        from analysis.catalogue.schema import features, knocks

        sa = self.sa
        with self.engine.connect() as conn:
            cases = conn.execute(sa.select(knocks.c.case_id).distinct()
                                 .where(knocks.c.valve_serial == valve)).scalars().all()
            names = conn.execute(sa.select(features.c.name).distinct()
                                 .join(knocks, knocks.c.id == features.c.knock_id)
                                 .where(knocks.c.valve_serial == valve)).scalars().all()
        return sorted(c for c in cases if c is not None), sorted(names)

    def valves(self) -> list[dict]:
        from analysis.catalogue.schema import runs, valves

        sa = self.sa
        with self.engine.connect() as conn:
            vs = [dict(r._mapping) for r in conn.execute(
                sa.select(valves).order_by(valves.c.serial))]
            counts = dict(conn.execute(sa.select(runs.c.valve_serial, sa.func.count())
                                       .group_by(runs.c.valve_serial)).all())
            last = {}
            for serial, verdict, status in conn.execute(
                    sa.select(runs.c.valve_serial, runs.c.verdict, runs.c.status)
                    .order_by(runs.c.started, runs.c.id)):
                last[serial] = verdict if status == "complete" else "INCOMPLETE"
        for v in vs:
            v["runs"] = int(counts.get(v["serial"], 0))
            v["last_verdict"] = last.get(v["serial"])
        return vs

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> Catalogue:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# the run uid ingest makes up for a folder whose files say no run (before run ids, or
# unreadable without a run record)
FOLDER_RUN_PREFIX = "folder-"


def _changed(path: Path, digest: str) -> bool:
    """Whether the file at ``path`` no longer has the content ``digest`` it was taken
    with. A file that could not be read and has changed since is being written (an
    ingest beside its run, a sync): analysed now it is another file than the one hashed,
    and filed it was a knock twice, once under a run made up for its folder ('running'
    for ever) and once under its own run."""
    try:
        return file_hash(path) != digest
    except OSError:
        return True


def _run_info(md: dict, record: dict | None, path: Path) -> RunInfo:
    """The run a recording belongs to: its run_uid, else its run folder's record, else a
    run per folder (recordings from before run ids). The valve's serial as catalogued
    (:func:`catalogue_serial`) needs the backend: the recording's, else the record's; a
    recording that says nothing (unreadable) with a record that does not either is filed
    under no valve."""
    rec = record or {}
    backend = md.get("backend") or rec.get("backend")
    uid = md.get("run_uid") or rec.get("run_uid") or FOLDER_RUN_PREFIX + hashlib.sha256(
        str(Path(path).resolve().parent).encode()).hexdigest()[:16]
    verdict = rec.get("verdict", {}) if isinstance(rec.get("verdict"), dict) else {}
    valve = md.get("valve", {}) if isinstance(md.get("valve"), dict) else {}
    return RunInfo(
        run_uid=str(uid), plan=str(md.get("plan") or rec.get("plan", "")),
        rig=str(md.get("rig") or rec.get("rig", "")), operator=str(md.get("operator", "")),
        valve_serial="" if not md and not backend else catalogue_serial(
            str(valve.get("serial") or rec.get("valve", {}).get("serial", "")
                if isinstance(rec.get("valve", {}), dict) else ""), backend),
        valve_type=str(valve.get("type", "")),
        software_version=str(md.get("software_version", "")),
        started=_num(rec.get("started")), ended=_num(rec.get("ended")),
        verdict=verdict.get("verdict"), cause=str(verdict.get("cause", "")),
        knocks_done=verdict.get("done"), knocks_planned=verdict.get("planned")
        or md.get("planned_knocks"), out_dir=str(Path(path).resolve().parent))


def catalogue_serial(serial: str, backend: str | None) -> str:
    """The serial a run's valve is catalogued under: a backend that does not measure a
    valve (the simulated rig, a replay) files it as ``backend:serial`` (``sim:R900-0001``),
    so its knocks never join a real valve's history or drift charts under the same
    serial. A real rig's, or an unknown backend's (older recordings), is the serial."""
    from drivers.backends import BACKENDS

    entry = BACKENDS.get(backend or "")
    if not serial or entry is None or entry.measures_a_valve or \
            serial.startswith(f"{backend}:"):
        return serial
    return f"{backend}:{serial}"


def new_run_uid() -> str:
    return uuid.uuid4().hex


__all__ = ["OIL_FEATURE", "Catalogue", "CatalogueError", "Ingested", "RunInfo",
           "catalogue_serial", "data_dir", "default_url", "file_hash", "new_run_uid"]
