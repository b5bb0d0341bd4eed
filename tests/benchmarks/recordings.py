"""Benchmark of the recordings room (a script, not a timed test).

    python tests/benchmarks/recordings.py [--json] [--seconds S]

write_samples_per_s   samples through Recorder (queue, encode, zstd chunks, summary)
read_samples_per_s    recordings.open + every channel decoded to numpy
write_vs_raw_zstd     write throughput / plain zstd (same level as the writer, 3) of the
                      same float32 sample bytes, measured in this run
bytes_per_sample      file size / samples (goal <= 1.25), default codec (float32)
*_f32delta            the same three figures with `--sample-codec f32delta` (lossless
                      delta of the float32 bit patterns in byte planes)
raw_zstd_bytes_per_sample
                      plain zstd of the samples laid out per channel, in the writer's
                      chunk span (0.25 s of data), and in 4 MiB pieces (..._4mib)
mdf4_write_vs_prvbench / mdf4_read_vs_prvbench / mdf4_bytes_per_sample
                      asammdf MDF4 (deflate, one channel group, save + read every channel)
                      time over prvbench's for the same data, and its size
rrd_seconds_10s_8ch   .rrd conversion of a 10 s, 8-channel, 10 kS/s recording
Data: 8 channels of transducer-like signals (14-bit quantised, noisy), 10 ms blocks.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

# This script shares its name with the package it measures: keep its own folder off
# the import path so `import recordings` finds the package.
_here = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _here]

import numpy as np  # noqa: E402
import zstandard  # noqa: E402

import recordings  # noqa: E402
from recordings import Recorder  # noqa: E402
from recordings.rerun_export import to_rrd  # noqa: E402

NAMES = ("p1_bar", "p2v_bar", "p3_bar", "x_mm", "x_rv_mm", "knock_line_v", "q2_lpm", "aux_v")


def make_data(n_ch: int, rate: float, seconds: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(rate * seconds)
    t = np.arange(n) / rate
    lsb = 20.0 / 2**14  # +-10 V over 14 bits, as an NI USB-6009
    out = np.empty((n_ch, n), dtype=np.float32)
    for c in range(n_ch):
        v = 3.0 + np.sin(2 * np.pi * (5 + c) * t) + rng.normal(0, 0.002, n)
        out[c] = np.round(v / lsb) * lsb * (10 + 10 * c)
    return out


def write(path: Path, data: np.ndarray, rate: float, block: int,
          codec: str = "float32") -> float:
    t = time.perf_counter()
    with Recorder(path, sample_codec=codec) as rec:
        hs = [rec.add_channel(NAMES[c % len(NAMES)] + (f"_{c}" if c >= len(NAMES) else ""),
                              "bar", rate) for c in range(data.shape[0])]
        for s in range(0, data.shape[1], block):
            for h, row in zip(hs, data, strict=True):
                rec.write_block(h, s, row[s:s + block])
    return time.perf_counter() - t


def _zstd_size(data: np.ndarray, span: int) -> int:
    """Bytes of zstd (level 3) over each span of samples, channel after channel."""
    cctx = zstandard.ZstdCompressor(level=3)
    return sum(len(cctx.compress(data[:, s:s + span].tobytes()))
               for s in range(0, data.shape[1], span))


def mdf4(path: Path, data: np.ndarray, rate: float) -> tuple[float, float]:
    """asammdf's MDF4 with deflate (the format of automotive test benches): write and read
    back every channel; (write s, read s)."""
    from asammdf import MDF, Signal
    from asammdf.blocks.v4_constants import CompressionAlgorithm

    t = time.perf_counter()
    ts = np.arange(data.shape[1]) / rate
    mdf = MDF(version="4.10")
    mdf.append([Signal(row, ts, name=f"ch{c}", unit="bar") for c, row in enumerate(data)])
    mdf.save(path, overwrite=True, compression=CompressionAlgorithm.DEFLATE)
    mdf.close()
    write_s = time.perf_counter() - t
    t = time.perf_counter()
    with MDF(path) as m:
        got = sum(len(m.get(f"ch{c}").samples) for c in range(data.shape[0]))
    assert got == data.size, (got, data.size)
    return write_s, time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seconds", type=float, default=10.0,
                    help="data length of the throughput run at 8 ch x 100 kS/s")
    ap.add_argument("--repeat", type=int, default=3, help="best of N runs")
    args = ap.parse_args()
    rate, block = 100_000.0, 1000
    data = make_data(8, rate, args.seconds)
    n = data.size
    raw = data.astype("<f4").tobytes()
    cctx = zstandard.ZstdCompressor(level=3)
    step = 4 << 20  # compress in writer-sized chunks
    codecs = ("float32", "f32delta")
    write_s = dict.fromkeys(codecs, float("inf"))
    read_s = dict.fromkeys(codecs, float("inf"))
    size = {}
    zstd_s = float("inf")
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):  # best of N, writers and zstd interleaved
            for codec in codecs:
                f = Path(tmp) / f"bench_{codec}.mcap"
                write_s[codec] = min(write_s[codec], write(f, data, rate, block, codec))
                t = time.perf_counter()
                rec = recordings.open(f)
                chans = rec.channels
                read_s[codec] = min(read_s[codec], time.perf_counter() - t)
                got = np.stack([chans[f"daq/{name}"].values for name in NAMES])
                rec.close()
                assert got.size == n, (got.size, n)
                size[codec] = f.stat().st_size
            t = time.perf_counter()
            for i in range(0, len(raw), step):
                cctx.compress(raw[i:i + step])
            zstd_s = min(zstd_s, time.perf_counter() - t)
        assert np.array_equal(got.view("<u4"), data.view("<u4")), "f32delta is not lossless"
        m4 = Path(tmp) / "bench.mf4"
        mdf_w = mdf_r = float("inf")
        for _ in range(args.repeat):
            w_s, r_s = mdf4(m4, data, rate)
            mdf_w, mdf_r = min(mdf_w, w_s), min(mdf_r, r_s)
        mdf_size = m4.stat().st_size
        small = Path(tmp) / "ten_s.mcap"
        write(small, make_data(8, 10_000.0, 10.0, seed=1), 10_000.0, 100)
        t = time.perf_counter()
        to_rrd(recordings.open(small), Path(tmp) / "ten_s.rrd")
        rrd_s = time.perf_counter() - t
    res = {
        "write_samples_per_s": n / write_s["float32"],
        "read_samples_per_s": n / read_s["float32"],
        "raw_zstd_samples_per_s": n / zstd_s,
        "write_vs_raw_zstd": zstd_s / write_s["float32"],
        "bytes_per_sample": size["float32"] / n,
        "write_samples_per_s_f32delta": n / write_s["f32delta"],
        "read_samples_per_s_f32delta": n / read_s["f32delta"],
        "write_vs_raw_zstd_f32delta": zstd_s / write_s["f32delta"],
        "bytes_per_sample_f32delta": size["f32delta"] / n,
        "raw_zstd_bytes_per_sample": _zstd_size(data, int(0.25 * rate)) / n,
        "raw_zstd_bytes_per_sample_4mib": sum(len(cctx.compress(raw[i:i + step]))
                                              for i in range(0, len(raw), step)) / n,
        "mdf4_write_vs_prvbench": mdf_w / write_s["float32"],
        "mdf4_read_vs_prvbench": mdf_r / read_s["float32"],
        "mdf4_bytes_per_sample": mdf_size / n,
        "rrd_seconds_10s_8ch": rrd_s,
        "samples": n,
    }
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:24s} {v:14.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
