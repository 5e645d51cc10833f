"""Shared by the figure scripts: flags, making a missing `hvs` output, one plot style."""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import matplotlib

import hvs_jax  # noqa: F401  (sets XLA_FLAGS before anything imports jax)

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "runs"
OUT = ROOT / "paper_figs" / "out"
SWEEPS = ROOT / "sweeps"

# One colour per thing compared, the same in every figure.
OURS = "#1f77b4"  # simulation (hvs_jax)
PAPER = "#d62728"  # the paper's reported numbers
HYBRID = "#1f77b4"
KINECT_ONLY = "#ff7f0e"
ETOH = "#ff7f0e"
EINH = "#2ca02c"
MODE_LABEL = {"hybrid": "Hybrid", "kinect_only": "Kinect-only"}
MODE_COLOR = {"hybrid": HYBRID, "kinect_only": KINECT_ONLY}
DPI = 110


def parser(description: str) -> argparse.ArgumentParser:
    """The flags every figure script takes: --runs (hvs outputs) and --out (the PNG's folder)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument(
        "--runs",
        type=Path,
        default=RUNS,
        help=f"folder of hvs outputs, made here when missing (default: {RUNS.relative_to(ROOT)}/)",
    )
    p.add_argument("--out", type=Path, default=OUT, help=f"folder for the PNG (default: {OUT.relative_to(ROOT)}/)")
    return p


def hvs(args: list[str]) -> None:
    """Run an `hvs` command in this process (it shares the compilation cache); raise if it fails."""
    from hvs_jax import cli

    args = [str(a) for a in args]
    print(f"running: hvs {' '.join(args)}", file=sys.stderr, flush=True)
    rc = cli.main(args)
    if rc != 0:
        raise SystemExit(f"hvs {' '.join(args)} failed with status {rc}")


def ensure(path: Path, args: list[str]) -> Path:
    """`path` (an hvs output file), after running `hvs args` if it does not exist yet."""
    path = Path(path)
    if not path.exists():
        hvs(args)
        if not path.exists():
            raise SystemExit(f"hvs {' '.join(map(str, args))} did not write {path}")
    return path


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


# Dotted config key -> (short name, what it is, factor from the config's unit to the shown one, shown unit).
PARAMS = {
    "goal.alpha": ("alpha", "the discount of Eq. 1", 1.0, ""),
    "goal.near_m": ("near", "alpha = 1 below it (Sec. 2.3)", 100.0, "cm"),
    "master.hysteresis_m": ("hysteresis", "EtoH -> EinH margin (Sec. 2.1)", 100.0, "cm"),
}
_SUFFIX_UNIT = {"_m": "m", "_s": "s", "_hz": "Hz", "_deg": "deg", "_rad": "rad", "_mm": "mm"}


def param_info(key: str) -> tuple[str, str, float, str]:
    """(short name, long axis label with unit, factor, unit) for a dotted config key."""
    if key in PARAMS:
        short, what, factor, unit = PARAMS[key]
        label = f"{short}, {what}"
    else:
        unit = next((u for s, u in _SUFFIX_UNIT.items() if key.endswith(s)), "")
        short, label, factor = key, key, 1.0
    return short, (f"{label} ({unit})" if unit else label), factor, unit


def default_value(key: str):
    """The default config's value of a dotted key (the paper's, where the paper gives one)."""
    from hvs_jax import config as config_lib

    return config_lib.get(config_lib.Config(), key)


def style() -> None:
    """Large enough to read in a README at half width."""
    plt.rcParams.update(
        {
            "figure.dpi": DPI,
            "savefig.dpi": DPI,
            "font.size": 10,
            "axes.titlesize": 11,
            "axes.labelsize": 10,
            "legend.fontsize": 9,
            "axes.grid": True,
            "grid.alpha": 0.3,
            "axes.spines.top": False,
            "axes.spines.right": False,
            "figure.constrained_layout.use": True,
        }
    )


def save(fig, out: Path, name: str) -> Path:
    """Write `fig` as out/name.png (256-colour palette: a third of the size), close it, print the path."""
    from PIL import Image

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.png"
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    buf.seek(0)
    with Image.open(buf) as im:
        im.convert("RGB").quantize(256).save(path, optimize=True)
    print(path)
    return path
