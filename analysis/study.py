"""Design studies on the twin: a grid or a Sobol / Latin-hypercube sample of case and valve
parameters, each case from its own steady state, run serially, on local processes or on
a dask.distributed cluster with bitwise the same results (each case is a pure function of
its inputs; the sample is drawn once, from the spec's seed, before any case runs).

A spec (TOML, validated like every prvbench file) declares what varies:

    [study]     name, description, method = "grid" | "sobol" | "lhs", samples, seed,
                duration_s
    [[grid]]    one block of a grid study: parameter -> list of values (the study is the
                union of each block's Cartesian product)
    [[vary]]    a sampled parameter: name, and range = [lo, hi] or normal = [mean, sd]
                (valve parameters as factors on the parameter file's value)
    [limits]    feature -> limit: the report gives the share of cases over it

Parameters: the case's volume_cm3, q20_lpm, p10_bar, p20_bar, t1_ms, and the twin's
parameters by name (prv.r_d, prv.c, prv.a, prv.b, ...), which take a factor on the file's
value. Results go to ``DIR/study.parquet`` (inputs, every feature, solver status) and
``DIR/index.html`` (line plots or heat maps of each metric over the varied inputs, the
sensitivity table); finished cases are kept in ``DIR/cases.jsonl`` as they end, so an
interrupted study resumes where it stopped (only a kept case of the same inputs,
duration, twin and software: ``case_keys``).

Sensitivity: standardised regression coefficients (SRC) of each feature on the varied
inputs, with the regression's R^2 (SRC^2 sums to R^2 for a linear response; a low R^2
says the response is not linear in the inputs and the SRCs describe it only partly).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from prvbench.errors import PrvbenchError
from prvbench.files import read_toml, shipped_or_path
from prvbench.schema import Text, integer, number, schema, unknown_key, validate
from sim.case import CASE_RANGES

SHIPPED = {"fig4-remedies": "study_fig4_remedies.toml", "tolerance": "study_tolerance.toml"}
CASE_KEYS = tuple(CASE_RANGES)      # volume_cm3, q20_lpm, p10_bar, p20_bar, t1_ms
MAX_CASES = 20_000
METRICS = ("p2v_max_bar", "t_p2v_max_s", "p2v_final_bar", "settled_s", "t_x_zero_s",
           "t_relief_end_s", "x_max_mm", "p1_swing_bar")
UNITS = {"p2v_max_bar": "bar", "t_p2v_max_s": "s", "p2v_final_bar": "bar", "settled_s": "s",
         "t_x_zero_s": "s", "t_relief_end_s": "s", "x_max_mm": "mm", "p1_swing_bar": "bar"}


class StudyError(PrvbenchError):
    """A study spec is invalid (file, key, reason)."""


@schema
class StudyMeta:
    name: Text
    description: Text = ""
    method: Literal["grid", "sobol", "lhs"] = "grid"
    samples: integer(1, MAX_CASES) = 64
    seed: integer(0, 2**31 - 1) = 1
    duration_s: number(0.02, 5.0) = 0.15


@schema
class Vary:
    name: Text
    range: list[number(-1e12, 1e12)] | None = None
    normal: list[number(-1e12, 1e12)] | None = None


@schema
class StudyFile:
    study: StudyMeta
    grid: list[dict[Text, list[number(-1e12, 1e12)]]] = field(default_factory=list)
    vary: list[Vary] = field(default_factory=list)
    limits: dict[Text, number(-1e12, 1e12)] = field(default_factory=dict)


@dataclass
class Study:
    name: str
    origin: str
    description: str
    method: str
    seed: int
    duration_s: float
    inputs: list[str]                      # varied parameters
    cases: list[dict[str, float]]          # one dict of inputs per case
    limits: dict[str, float]
    blocks: list[list[int]] = field(default_factory=list)   # grid: case indices per block


def _check_values(name: str, values, origin: str, where: str) -> None:
    """A case key inside the bench's range (sim.case.CASE_RANGES); a twin parameter's
    factor above 0 that keeps the parameter inside its plausible range
    (sim.parameters.SCHEMA). A value outside is a typo or a sampled tail no valve has,
    refused before the study runs rather than simulated or counted as a failed case
    (whose message named the twin's parameter file, not the study)."""
    if name in CASE_RANGES:
        lo, hi, unit = CASE_RANGES[name]
        bad = [float(v) for v in values if not lo <= v <= hi]
        what = f"from {lo:g} to {hi:g} {unit}"
    else:
        lo, hi, what = _factor_range(name)
        bad = [float(v) for v in values if not (v > 0 and lo <= v <= hi)]
    if bad:
        raise StudyError(f"{origin}: {where}: must be {what}; {len(bad)} of {len(values)} "
                         f"value(s) are not (first: {bad[0]:g})")


def _factor_range(name: str) -> tuple[float, float, str]:
    """The factors on the shipped file's value of a twin parameter that keep it inside
    its plausible range, and how to say it."""
    from sim.parameters import SCHEMA
    from sim.units import from_si

    p, spec = _params()[name], SCHEMA[name]
    if p.value > 0:
        lo, hi = spec.lo / p.value, spec.hi / p.value
    elif p.value < 0:
        lo, hi = spec.hi / p.value, spec.lo / p.value
    else:                          # 0 stays 0 whatever the factor
        return 0.0, math.inf, "a factor above 0 on the file's value"
    return lo, hi, (f"a factor above 0 on the file's value that keeps it plausible "
                    f"({max(lo, 0.0):.4g} .. {hi:.4g}: {name} is {p.file_value:g} {p.unit}, "
                    f"plausible {from_si(spec.lo, p.unit):g} .. "
                    f"{from_si(spec.hi, p.unit):g} {p.unit})")


def _check_name(name: str, origin: str, where: str) -> None:
    from sim.parameters import SCHEMA

    if name in CASE_KEYS or name in SCHEMA:
        return
    raise StudyError(f"{origin}: {where}: {name!r} is not a case key or a twin parameter; "
                     f"{unknown_key(name, CASE_KEYS + tuple(SCHEMA))}")


def parse_study(data: Any, origin: str) -> Study:
    f = validate(StudyFile, data, origin, StudyError)
    for k in f.limits:
        if k not in METRICS:
            raise StudyError(f"{origin}: limits.{k}: {unknown_key(k, METRICS)}")
    if f.study.method == "grid":
        if not f.grid:
            raise StudyError(f"{origin}: grid: a grid study needs at least one [[grid]] block")
        cases, blocks, inputs = [], [], []
        for b, block in enumerate(f.grid):
            if not block:
                raise StudyError(f"{origin}: grid[{b}]: empty block")
            for name, values in block.items():
                _check_name(name, origin, f"grid[{b}].{name}")
                if not values:
                    raise StudyError(f"{origin}: grid[{b}].{name}: empty list of values")
                _check_values(name, values, origin, f"grid[{b}].{name}")
                if name not in inputs:
                    inputs.append(name)
            n = math.prod(len(v) for v in block.values())
            if len(cases) + n > MAX_CASES:
                raise StudyError(f"{origin}: grid[{b}]: {len(cases) + n} cases exceed the "
                                 f"limit of {MAX_CASES}")
            names = list(block)
            idx = []
            for combo in np.array(np.meshgrid(*[block[k] for k in names],
                                              indexing="ij")).reshape(len(names), -1).T:
                idx.append(len(cases))
                cases.append({k: float(v) for k, v in zip(names, combo, strict=True)})
            blocks.append(idx)
        base = _defaults(inputs)       # a block that does not vary an input holds it here
        cases = [{**base, **c} for c in cases]
        return Study(f.study.name, origin, f.study.description, "grid", f.study.seed,
                     f.study.duration_s, inputs, cases, dict(f.limits), blocks)
    if not f.vary:
        raise StudyError(f"{origin}: vary: a {f.study.method} study needs [[vary]] entries")
    for i, v in enumerate(f.vary):
        _check_name(v.name, origin, f"vary[{i}].name")
        if (v.range is None) == (v.normal is None):
            raise StudyError(f"{origin}: vary[{i}]: give exactly one of range = [lo, hi] or "
                             "normal = [mean, sd]")
        pair = v.range if v.range is not None else v.normal
        if len(pair) != 2:
            raise StudyError(f"{origin}: vary[{i}]: expected two numbers, got {pair!r}")
        if v.range is not None and not v.range[0] < v.range[1]:
            raise StudyError(f"{origin}: vary[{i}].range: empty range {v.range!r}")
        if v.normal is not None and not v.normal[1] > 0:
            raise StudyError(f"{origin}: vary[{i}].normal: the sd must be > 0")
        if v.range is not None:
            _check_values(v.name, v.range, origin, f"vary[{i}].range")
    u = _unit_sample(f.study.method, len(f.vary), f.study.samples, f.study.seed)
    from scipy.stats import norm

    cases = []
    for row in u:
        c = {}
        for v, x in zip(f.vary, row, strict=True):
            if v.range is not None:
                c[v.name] = float(v.range[0] + x * (v.range[1] - v.range[0]))
            else:
                c[v.name] = float(v.normal[0] + v.normal[1] * norm.ppf(np.clip(x, 1e-9,
                                                                          1 - 1e-9)))
        cases.append(c)
    for i, v in enumerate(f.vary):          # a normal's samples: its tails, as drawn
        if v.normal is not None:
            _check_values(v.name, [c[v.name] for c in cases], origin,
                          f"vary[{i}].normal (its samples)")
    return Study(f.study.name, origin, f.study.description, f.study.method, f.study.seed,
                 f.study.duration_s, [v.name for v in f.vary], cases, dict(f.limits))


def _defaults(inputs: list[str]) -> dict[str, float]:
    """The parameter file's value of each input (case keys in their units; twin
    parameters as the factor 1)."""
    from sim.units import CM3, LPM

    p = _params()
    case = {"volume_cm3": p.si("load.V") / CM3, "q20_lpm": p.si("prv.q20") / LPM,
            "p10_bar": p.si("relief.p10") / 1e5, "p20_bar": p.si("prv.p20") / 1e5,
            "t1_ms": p.si("load.t1") * 1e3}
    return {k: case.get(k, 1.0) for k in inputs}


def _unit_sample(method: str, d: int, n: int, seed: int) -> np.ndarray:
    from scipy.stats import qmc

    if method == "sobol":
        return qmc.Sobol(d, scramble=True, seed=seed).random(n)
    return qmc.LatinHypercube(d, seed=seed).random(n)


def load_study(name_or_path: str | Path) -> Study:
    p = shipped_or_path(name_or_path, "analysis", SHIPPED, StudyError, "study")
    if p.is_dir():
        raise StudyError(f"{p}: is a folder; expected a study TOML or a shipped study "
                         f"({', '.join(SHIPPED)})")
    return parse_study(read_toml(p, StudyError, "study spec"), str(p))


# -- one case -------------------------------------------------------------------------
def run_case(inputs: dict[str, float], duration_s: float) -> dict[str, Any]:
    """The twin from the case's steady state through the knock: every feature and the
    solver's status. Never raises: a failed or diverged case is a row with its status."""
    from sim import Case, simulate
    from sim.features import knock_features

    params = _params()
    try:
        case = Case(**{k: inputs[k] for k in CASE_KEYS if k in inputs})
        over = {k.replace(".", "__"): params.si(k) * v for k, v in inputs.items()
                if k not in CASE_KEYS}
        p = params.with_values("study", **over) if over else params
        r = simulate(case, p, duration_s=duration_s, rate_hz=2000.0, pre_s=0.005)
        f = knock_features(r.t_s, r["p1_bar"], r["p2v_bar"], r["x_mm"], p.si("prv.l0") * 1e3)
    except Exception as e:
        return {**{m: None for m in METRICS}, "status": "failed",
                "message": f"{type(e).__name__}: {e}"}
    out = {m: (float(f[m]) if math.isfinite(f[m]) else None) for m in METRICS}
    bad = [m for m in ("p2v_max_bar", "p2v_final_bar") if out[m] is None or
           abs(out[m]) > 1e4]
    return {**out, "status": "diverged" if bad else "ok",
            "message": f"non-finite {', '.join(bad)}" if bad else ""}


_PARAMS = None


def _params():
    global _PARAMS
    if _PARAMS is None:
        from sim import load_parameters

        _PARAMS = load_parameters()
    return _PARAMS


def _run_indexed(item: tuple[int, dict[str, float], float]) -> tuple[int, dict]:
    i, inputs, duration = item
    return i, run_case(inputs, duration)


# -- the study ------------------------------------------------------------------------
def case_keys(study: Study) -> list[str]:
    """What each case's result depends on, as a digest: its inputs, the simulated
    duration, the twin's parameter set and the software. A kept result is reused only
    under the same key, so an edited spec, a new parameter fit or another version
    recomputes."""
    import hashlib

    from prvbench import version

    common = json.dumps({"duration_s": study.duration_s, "software": version(),
                         "twin": _params().to_table()}, sort_keys=True, default=str)
    return [hashlib.sha256((common + json.dumps(c, sort_keys=True)).encode()).hexdigest()
            for c in study.cases]


def run_study(study: Study, out_dir: Path, workers: int = 1, dask: str | None = None,
              progress=None) -> list[dict]:
    """Every case (resuming from DIR/cases.jsonl), then study.parquet and index.html."""
    from prvbench.files import ensure_writable_dir

    out = ensure_writable_dir(Path(out_dir))
    log = out / "cases.jsonl"
    keys = case_keys(study)
    done: dict[int, dict] = {}
    if log.exists():
        for line in log.read_text(encoding="utf-8").splitlines():
            try:
                row = json.loads(line)
                i = int(row["case"])
            except (ValueError, KeyError, TypeError):
                continue              # a line cut by the interruption: redone
            # only a result of this very case: an edited spec of the same name and size
            # (q20 10 -> 12 l/min) was given the old case's numbers
            if 0 <= i < len(keys) and row.get("key") == keys[i]:
                done[i] = row["result"]
    todo = [(i, c, study.duration_s) for i, c in enumerate(study.cases) if i not in done]
    with log.open("a", encoding="utf-8") as fh:
        def keep(i: int, res: dict) -> None:
            done[i] = res
            fh.write(json.dumps({"study": study.name, "n": len(study.cases), "case": i,
                                 "key": keys[i], "result": res}) + "\n")
            fh.flush()
            if progress is not None:
                progress(len(done), len(study.cases))

        for i, res in _execute(todo, workers, dask):
            keep(i, res)
    rows = [{"case": i, **study.cases[i], **done[i]} for i in range(len(study.cases))]
    write_parquet(rows, study, out / "study.parquet")
    from analysis.study_report import write_study_report

    write_study_report(study, rows, out)
    return rows


def _execute(todo: list, workers: int, dask: str | None):
    if dask:
        from analysis.dask_client import connect

        with connect(dask) as client:
            from distributed import as_completed

            futs = client.map(_run_indexed, todo, pure=False)
            for fut in as_completed(futs):
                yield fut.result()
        return
    if workers > 1 and len(todo) >= 4 * workers:
        from analysis.pool import warm_pool

        with warm_pool(workers) as ex:
            yield from ex.map(_run_indexed, todo, chunksize=max(1, len(todo) //
                                                                (8 * workers)))
        return
    for item in todo:
        yield _run_indexed(item)


def write_parquet(rows: list[dict], study: Study, path: Path) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = ["case", *study.inputs, *METRICS, "status", "message"]
    table = pa.table({c: [r.get(c) for r in rows] for c in cols})
    meta = {b"prvbench.study": json.dumps({
        "name": study.name, "method": study.method, "seed": study.seed,
        "duration_s": study.duration_s, "inputs": study.inputs,
        "units": UNITS, "source": study.origin}).encode()}
    pq.write_table(table.replace_schema_metadata(meta), path)
    return path


def sensitivity(rows: list[dict], inputs: list[str]) -> dict[str, dict]:
    """Standardised regression coefficients of each metric on the inputs, and R^2."""
    ok = [r for r in rows if r["status"] == "ok"]
    out = {}
    if len(ok) < len(inputs) + 2:
        return out
    X = np.array([[r[k] for k in inputs] for r in ok], dtype=float)
    sx = X.std(axis=0)
    keep = sx > 0
    for m in METRICS:
        y = np.array([np.nan if r[m] is None else r[m] for r in ok], dtype=float)
        sel = np.isfinite(y)
        if sel.sum() < keep.sum() + 2 or y[sel].std() == 0:
            continue
        Z = (X[sel][:, keep] - X[sel][:, keep].mean(axis=0)) / sx[keep]
        yz = (y[sel] - y[sel].mean()) / y[sel].std()
        coef, *_ = np.linalg.lstsq(Z, yz, rcond=None)
        r2 = 1.0 - float(np.sum((yz - Z @ coef) ** 2) / np.sum(yz ** 2))
        src = dict.fromkeys(inputs, 0.0)
        for k, c in zip([k for k, kk in zip(inputs, keep, strict=True) if kk], coef,
                        strict=True):
            src[k] = float(c)
        out[m] = {"src": src, "r2": r2}
    return out


__all__ = ["METRICS", "SHIPPED", "Study", "StudyError", "load_study", "parse_study",
           "run_case", "run_study", "sensitivity"]
