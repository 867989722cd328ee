"""Results file, plot and table of the iteration benchmark's rows (benchmarks/results/iteration.json).

``write_rows`` merges new rows into the file (other devices' rows kept, this device's replaced).
``plot_rows`` draws median milliseconds per iteration against particles per part N on log-log axes: one
panel per object, one colour per stage (the full step "total" in black, the Open3D peer unary dashed red),
one line style per device. ``format_table`` prints one line per (device, object, N).

Usage: python benchmarks/plot_iteration.py [--json benchmarks/results/iteration.json] [--out PNG]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from wbp.benchutil import device_key, replaced_by

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "iteration.json"
OBJECTS = ("clamp", "scene8")
STAGE_COLORS = {
    "total": "black",
    "augment": "tab:gray",
    "unary": "tab:blue",
    "messages": "tab:orange",
    "resample": "tab:green",
    "unary_peer": "tab:red",
}
"""Colour of each stage's line."""


def write_rows(rows: list[dict], path: pathlib.Path, merge: bool = False) -> list[dict]:
    """Merge rows into the JSON file: other devices' rows are kept, this device's replaced (a device is
    ``wbp.benchutil.device_key``: the row's device and its CPU or GPU model).

    Args:
        rows: New rows.
        path: The results file (created with its folder if missing).
        merge: Replace only earlier rows of the same (device, object, n_particles) as a new row.

    Returns:
        Every row now in the file.
    """
    old = json.loads(path.read_text()) if path.exists() else []
    fields = ("object", "n_particles") if merge else ()
    keys = {(*device_key(r), *(r[f] for f in fields)) for r in rows}
    kept = [r for r in old if not replaced_by(r, keys, fields)]
    merged = kept + rows
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(merged, indent=2) + "\n")
    return merged


def device_label(row: dict) -> str:
    """A row's device as the plot and the table name it: the GPU's name, or "cpu (<model>)"."""
    dev, name = device_key(row)
    return f"cpu ({name})" if dev == "cpu" and name else str(dev)


def plot_rows(rows: list[dict], path: pathlib.Path) -> None:
    """Log-log plot of median ms per iteration against N per stage and device, one panel per object.

    Args:
        rows: Benchmark rows; rows without a positive ``median_ms`` (skipped ones) are left out.
        path: PNG to write (its folder is created).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if (r.get("median_ms") or 0) > 0]
    # A stage that never takes 10 us (augmentation off) is launch overhead only; leave it out.
    shown = {s for s in STAGE_COLORS if any(r["stage"] == s and r["median_ms"] >= 0.01 for r in rows)}
    n_all = [r["n_particles"] for r in rows] or [1]
    objects = [o for o in OBJECTS if any(r["object"] == o for r in rows)] or ["(no rows)"]
    devices = list(dict.fromkeys(device_label(r) for r in rows))
    styles = ["-", ":", "-.", (0, (5, 1, 1, 1))]
    fig, axes = plt.subplots(1, len(objects), figsize=(6.5 * len(objects), 4.8), squeeze=False)
    for ax, obj in zip(axes[0], objects, strict=True):
        for di, dev in enumerate(devices):
            for stage, color in STAGE_COLORS.items():
                if stage not in shown:
                    continue
                pts = sorted(
                    (r["n_particles"], r["median_ms"])
                    for r in rows
                    if r["object"] == obj and device_label(r) == dev and r["stage"] == stage
                )
                if not pts:
                    continue
                x, y = zip(*pts, strict=True)
                style = "--" if stage == "unary_peer" and len(devices) == 1 else styles[di % len(styles)]
                name = "unary, open3d peer" if stage == "unary_peer" else stage
                label = name if len(devices) == 1 else f"{name} ({dev})"
                width = 2.2 if stage == "total" else 1.3
                ax.loglog(x, y, linestyle=style, color=color, marker="o", ms=4, lw=width, label=label)
        parts = next((r.get("n_parts") for r in rows if r["object"] == obj), None)
        ax.set_title(obj if parts is None else f"{obj} ({parts} parts)")
        ax.set_xlabel("particles per part N")
        ax.set_ylabel("ms per iteration (median)")
        ax.set_xlim(min(n_all) / 1.5, max(n_all) * 1.5)
        ax.grid(True, which="both", alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
    title = "wbp: time per NBP iteration by stage"
    fig.suptitle(title + (f" ({devices[0]})" if len(devices) == 1 else ""))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def format_table(rows: list[dict]) -> str:
    """One line per (device, object, N): total and stage medians [ms], peer unary and ratio, set-up, memory.

    Args:
        rows: Benchmark rows.

    Returns:
        The table as text ("skip" marks a skipped measurement, "-" a missing one).
    """
    head = (
        f"{'device':<22.22} {'object':<7} {'N':>6} {'M':>5} {'total':>9} {'augment':>8} {'unary':>9} "
        f"{'messages':>9} {'resample':>9} {'peer':>9} {'ratio':>6} {'setup s':>8} {'compile s':>9} "
        f"{'mem MB':>7}"
    )
    lines = ["median ms per iteration", head]
    groups: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        groups.setdefault((device_label(r), r["object"], r["n_particles"]), {})[r["stage"]] = r
    for (dev, obj, n), g in groups.items():

        def ms(stage: str, g: dict = g) -> str:
            r = g.get(stage)
            if r is None:
                return "-"
            return "skip" if r.get("median_ms") is None else f"{r['median_ms']:.2f}"

        first = g.get("total", next(iter(g.values())))
        ratio = g.get("unary_peer", {}).get("ratio")
        mem = first.get("mem_mb")
        lines.append(
            f"{dev:<22.22} {obj:<7} {n:>6} {first.get('message_particles', 0):>5} {ms('total'):>9} "
            f"{ms('augment'):>8} {ms('unary'):>9} {ms('messages'):>9} {ms('resample'):>9} "
            f"{ms('unary_peer'):>9} {'-' if not ratio else f'{ratio:.1f}':>6} "
            f"{first.get('setup_s') or 0:>8.2f} {first.get('compile_s') or 0:>9.2f} "
            f"{'-' if mem is None else f'{mem:.0f}':>7}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Re-draw the plot (and print the table) from a results file; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", default=str(RESULTS), help="results file")
    parser.add_argument("--out", default="", help="PNG (default: the results file with .png)")
    args = parser.parse_args(argv)
    path = pathlib.Path(args.json)
    rows = json.loads(path.read_text())
    out = pathlib.Path(args.out) if args.out else path.with_suffix(".png")
    plot_rows(rows, out)
    print(format_table(rows))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
