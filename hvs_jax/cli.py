"""The `hvs` command line. Bad input: one line on stderr and exit status 2, no traceback."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import hvs_jax  # noqa: F401  (sets XLA flags before jax starts)
from hvs_jax.config import ConfigError

EXIT_USAGE = 2


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not usage + error
        raise UsageError(f"{self.prog}: {message}")


def out_dir(value: str) -> Path:
    """An output folder: created if missing; an existing file is an error."""
    path = Path(value)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {value}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out {value}: cannot create folder ({e.strerror})") from None
    return path


def positive_int(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {n}")
    return n


def seed_int(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {value!r}") from None
    if not 0 <= n < 2**32:
        raise argparse.ArgumentTypeError(f"seed must be in [0, 2^32), got {n}")
    return n


def cmd_info(args) -> int:
    import jax

    from hvs_jax import bench, workcell

    wc = workcell.load(args.config)
    info = {
        "workcell": wc.summary(),
        "versions": bench.versions(),
        "machine": bench.machine(),
        "compilation_cache": jax.config.jax_compilation_cache_dir,
    }
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    w, m = info["workcell"], info["machine"]
    print(f"hvs_jax {hvs_jax.__version__}: hybrid multi-camera visual servoing (IROS 2018)")
    print(f"workcell  inverted UR10 at {w['mount_height_m']} m, tool '{w['tool']}', "
          f"nq={w['nq']} nbody={w['nbody']} ngeom={w['ngeom']} nmocap={w['nmocap']}")
    print(f"          cameras {', '.join(w['cameras'])}")
    print(f"          physics dt {w['timestep_s'] * 1e3:g} ms, {w['integrator']}")
    print("versions  " + ", ".join(f"{k} {v}" for k, v in info["versions"].items() if v))
    print(f"jax       backend {m['jax_backend']}, devices {', '.join(m['jax_devices'])}")
    print(f"XLA_FLAGS {m['xla_flags']}")
    print(f"cache     {info['compilation_cache']}")
    return 0


def cmd_bench(args) -> int:
    from hvs_jax import bench

    out = out_dir(args.out)
    s = bench.run(out, seed=args.seed, batch=args.batch, steps=args.steps,
                  progress=lambda msg: print(msg, file=sys.stderr, flush=True))
    for key in ("mjx_vs_native_physics", "kinematics_vs_pytorch_kinematics", "compile_cold_s", "compile_warm_s"):
        v = s[key]
        print(f"{key:36s} {v:.3f}" if v is not None else f"{key:36s} n/a")
    print(f"wrote {out / 'summary.json'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="hvs", description="Hybrid multi-camera visual servoing, simulated in batch (JAX + MJX).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    info = sub.add_parser("info", help="workcell summary, package versions, JAX devices, XLA flags")
    info.add_argument("--config", help="TOML config (default: the built-in defaults)")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(fn=cmd_info)

    b = sub.add_parser("bench", help="throughput and compile-time ratios -> DIR/summary.json")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--seed", type=seed_int, default=0)
    b.add_argument("--batch", type=positive_int, default=1024, help="physics rollouts (default 1024)")
    b.add_argument("--steps", type=positive_int, default=200, help="physics steps per rollout (default 200)")
    b.set_defaults(fn=cmd_bench)
    return p


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return args.fn(args)
    except (UsageError, ConfigError) as e:
        print(f"hvs: error: {e}" if not str(e).startswith("hvs") else f"{e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("hvs: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
