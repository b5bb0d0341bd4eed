"""``prvbench devices``: the configured backends and whether each one works here."""

from __future__ import annotations

import argparse
import sys

from bench.cli_common import error, wide_console


def add_commands(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("devices", help="list and check the rig's DAQ and CAN backends")
    d.add_argument("--rig", default="sim", metavar="RIG",
                   help="shipped rig name (sim, ni) or a rig TOML (default: sim)")
    d.set_defaults(func=run_devices)


def run_devices(args: argparse.Namespace) -> int:
    from rich.table import Table

    from drivers.config import load_rig_config
    from drivers.devices import check_all
    from drivers.errors import ConfigError

    try:
        cfg = load_rig_config(args.rig)
    except ConfigError as e:
        return error(str(e))
    checks = check_all(cfg)
    t = Table(title=f"prvbench devices: {cfg.name} ({cfg.origin})")
    for col in ("part", "status", "detail"):
        t.add_column(col)
    for c in checks:
        status = "info" if c.info else ("[green]ok[/]" if c.ok else "[red]UNUSABLE[/]")
        t.add_row(c.part, status, c.detail)
    wide_console(140).print(t)
    bad = [c.part for c in checks if not c.ok]
    if bad:
        print(f"unusable: {', '.join(bad)}", file=sys.stderr)
        return 1
    return 0
