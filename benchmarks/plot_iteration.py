"""Results file, plot and table of the iteration benchmark's rows (benchmarks/results/iteration.json).

``write_rows`` merges new rows into the file: other devices' rows and rows of other settings (``SETTINGS``)
are kept, this device's rows of these settings replaced. ``plot_rows`` draws median milliseconds per
iteration against particles per part N on log-log axes: one panel per object, one colour per stage (the full
step "total" in black, the Open3D peer unary dashed red), one line style per device and settings.
``format_table`` prints one line per (settings, device, object, N).

Usage: python benchmarks/plot_iteration.py [--json benchmarks/results/iteration.json] [--out PNG]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

from wbp.benchutil import device_key, replaced_by
from wbp.types import WbpError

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
SETTINGS = ("width", "height", "method", "message_cap", "seed")
"""Row fields of the settings that change a measurement: rows of other settings neither replace each other nor
share a curve. Rows written before "message_cap" (--message-particles) and "seed" were recorded count as the
defaults, cap 1000 (or their M where it is below N) and seed 0."""
DEFAULT_MESSAGE_CAP = 1000
"""bench_iteration.py's default --message-particles."""
WBP_STAGES = ("augment", "unary", "messages", "resample")
"""wbp's stages (bench_iteration.py ``STAGES``); "total" is the full step."""
ROW_FIELDS = ("device", "object", "n_particles", "stage")
"""Fields every row has."""


def settings_of(row: dict) -> tuple:
    """A row's ``SETTINGS`` values, with the defaults of rows written before some were recorded."""
    cap, m, n = row.get("message_cap"), row.get("message_particles"), row.get("n_particles")
    if "message_cap" not in row:
        cap = m if isinstance(m, int) and isinstance(n, int) and 0 < m < n else DEFAULT_MESSAGE_CAP
    seed = row.get("seed", 0)
    return row.get("width"), row.get("height"), row.get("method"), cap, seed


def settings_parts(row: dict) -> tuple[str, ...]:
    """A row's settings as the plot and the table name them: "640x480", "MP+RGB-D", "M <= 1000", "seed 0"."""
    width, height, method, cap, seed = settings_of(row)
    return f"{width}x{height}", str(method), f"M <= {cap or 'N'}", f"seed {seed}"


def settings_text(row: dict) -> str:
    """``settings_parts`` in one string, e.g. "640x480, MP+RGB-D, M <= 1000, seed 0"."""
    return ", ".join(settings_parts(row))


def read_rows(path: pathlib.Path) -> list[dict]:
    """The rows of a results file ([] when it does not exist).

    Raises:
        WbpError: The path is a folder, or the file is unreadable or not a JSON list of benchmark rows.
    """
    if not path.exists():
        return []
    if path.is_dir():
        raise WbpError(f"{path} is a folder, not a results .json file")
    try:
        rows = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise WbpError(f"{path}: not a readable results JSON file ({e})") from None
    if not isinstance(rows, list) or not all(
        isinstance(r, dict) and set(ROW_FIELDS) <= r.keys() for r in rows
    ):
        raise WbpError(f"{path}: not a JSON list of benchmark rows (each with {', '.join(ROW_FIELDS)})")
    return rows


def check_out(path: str | pathlib.Path) -> None:
    """Refuse a results path (--out) that ``write_rows`` could not write, before any timing.

    Raises:
        WbpError: Not a .json file, or a folder, an unreadable or foreign file, or in a folder that cannot be
            written.
    """
    text, path = str(path), pathlib.Path(path)
    if path.suffix.lower() != ".json":
        raise WbpError(f"--out must be a .json file (the plot goes beside it as .png), got {text!r}")
    read_rows(path)
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if (
        not folder.is_dir()
        or not os.access(folder, os.W_OK)
        or (path.exists() and not os.access(path, os.W_OK))
    ):
        raise WbpError(f"--out {path}: cannot write there")


def write_rows(rows: list[dict], path: pathlib.Path, merge: bool = False) -> list[dict]:
    """Merge rows into the JSON file: other devices' rows and rows of other ``SETTINGS`` are kept, this
    device's rows of these settings replaced (a device is ``wbp.benchutil.device_key``: the row's device and
    its CPU or GPU model).

    Args:
        rows: New rows.
        path: The results file (created with its folder if missing).
        merge: Replace only earlier rows of the same device, settings, object, n_particles and stage as a new
            row; a skipped new row (no ``median_ms``) keeps an earlier measured one instead (printed).

    Returns:
        Every row now in the file.

    Raises:
        WbpError: The file there is not a results file (``read_rows``).
    """
    old = read_rows(path)
    fields = (*SETTINGS, *(("object", "n_particles", "stage") if merge else ()))

    def keyed(r: dict) -> dict:
        return {**r, **dict(zip(SETTINGS, settings_of(r), strict=True))}

    def key(r: dict) -> tuple:
        return (*device_key(r), *(keyed(r).get(f) for f in fields))

    new, kept_measured = [], []
    for r in rows:
        earlier = []
        if merge and r.get("median_ms") is None:  # over budget: keep an earlier measurement of it
            earlier = [
                o for o in old if o.get("median_ms") is not None and replaced_by(keyed(o), {key(r)}, fields)
            ]
        kept_measured += earlier
        if not earlier:
            new.append(r)
    keys = {key(r) for r in new}
    merged = [r for r in old if not replaced_by(keyed(r), keys, fields)] + new
    if kept_measured:
        which = sorted({f"{r['object']} N={r['n_particles']}" for r in kept_measured})
        print(f"note: {path}: kept the earlier measured rows of {', '.join(which)} (skipped in this run)")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(merged, indent=2) + "\n")
    return merged


def device_label(row: dict) -> str:
    """A row's device as the plot and the table name it: the GPU's name, or "cpu (<model>)"."""
    dev, name = device_key(row)
    return f"cpu ({name})" if dev == "cpu" and name else str(dev)


def plot_rows(rows: list[dict], path: pathlib.Path) -> None:
    """Log-log plot of median ms per iteration against N per stage, device and settings (a curve never joins
    rows of two devices or settings), one panel per object; the title names the device and settings all share.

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
    series = list(dict.fromkeys((device_label(r), *settings_parts(r)) for r in rows))
    varies = [len({s[i] for s in series}) > 1 for i in range(len(series[0]))] if series else []

    def name_of(s: tuple[str, ...], shared: bool) -> str:  # the parts all series share, or those they do not
        return ", ".join(p for p, v in zip(s, varies, strict=True) if v != shared)

    styles = ["-", ":", "-.", (0, (5, 1, 1, 1))]
    fig, axes = plt.subplots(1, len(objects), figsize=(6.5 * len(objects), 4.8), squeeze=False)
    for ax, obj in zip(axes[0], objects, strict=True):
        for di, ser in enumerate(series):
            for stage, color in STAGE_COLORS.items():
                if stage not in shown:
                    continue
                pts = sorted(
                    (r["n_particles"], r["median_ms"])
                    for r in rows
                    if r["object"] == obj
                    and (device_label(r), *settings_parts(r)) == ser
                    and r["stage"] == stage
                )
                if not pts:
                    continue
                x, y = zip(*pts, strict=True)
                style = "--" if stage == "unary_peer" and len(series) == 1 else styles[di % len(styles)]
                name = "unary, open3d peer" if stage == "unary_peer" else stage
                label = name if len(series) == 1 else f"{name} ({name_of(ser, False)})"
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
    shared = name_of(series[0], True) if series else ""
    fig.suptitle(title + (f"\n{shared}" if shared else ""), fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def format_table(rows: list[dict]) -> str:
    """One line per (settings, device, object, N): total and stage medians [ms], peer unary and ratio, set-up,
    memory; notes on the CPU's memory figure (the process RSS) and on a stage median above the total.

    Args:
        rows: Benchmark rows.

    Returns:
        The table as text ("skip" marks a skipped measurement, "-" a missing one).
    """
    head = (
        f"{'device':<22.22} {'object':<7} {'N':>6} {'M':>5} {'total':>9} {'+flips':>9} {'augment':>8} "
        f"{'unary':>9} "
        f"{'messages':>9} {'resample':>9} {'peer':>9} {'ratio':>6} {'setup s':>8} {'compile s':>9} "
        f"{'mem MB':>7} {'buf MB':>7}"
    )
    lines, spread, rss, block = [], [], False, None
    groups: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        key = (settings_text(r), device_label(r), r["object"], r["n_particles"])
        groups.setdefault(key, {})[r["stage"]] = r
    blocks = list(dict.fromkeys(k[0] for k in groups))  # one block per settings, in the rows' order
    for (settings, dev, obj, n), g in sorted(groups.items(), key=lambda kv: blocks.index(kv[0][0])):
        if settings != block:
            lines += [f"median ms per iteration ({settings})", head]
            block = settings

        def ms(stage: str, g: dict = g) -> str:
            r = g.get(stage)
            if r is None:
                return "-"
            return "skip" if r.get("median_ms") is None else f"{r['median_ms']:.2f}"

        def amortised(g: dict = g) -> str:
            value = (g.get("total") or {}).get("amortised_ms")
            return "-" if value is None else f"{value:.2f}"

        first = g.get("total", next(iter(g.values())))
        ratio = g.get("unary_peer", {}).get("ratio")
        mem, buf = first.get("mem_mb"), first.get("buffers_mb")
        rss |= mem is not None and first.get("mem_kind") == "process rss"
        mark = "*" if first.get("mem_kind") == "process rss" else ""
        lines.append(
            f"{dev:<22.22} {obj:<7} {n:>6} {first.get('message_particles', 0):>5} {ms('total'):>9} "
            f"{amortised(g):>9} {ms('augment'):>8} {ms('unary'):>9} {ms('messages'):>9} {ms('resample'):>9} "
            f"{ms('unary_peer'):>9} {'-' if not ratio else f'{ratio:.1f}':>6} "
            f"{first.get('setup_s') or 0:>8.2f} {first.get('compile_s') or 0:>9.2f} "
            f"{'-' if mem is None else f'{mem:.0f}{mark}':>7} {'-' if buf is None else f'{buf:.1f}':>7}"
        )
        total = g.get("total", {})
        stage_ms = [g[st]["median_ms"] for st in WBP_STAGES if (g.get(st) or {}).get("median_ms") is not None]
        if total.get("median_ms") is not None and stage_ms and max(stage_ms) > total["median_ms"]:
            spread.append(
                f"{obj} N={n}: total p10-p90 {total.get('p10_ms', 0):.2f}-{total.get('p90_ms', 0):.2f} ms "
                f"over {total.get('iterations', '?')} steps"
            )
    lines.append(
        "total: the median step without the object flips; +flips: with them amortised (their median call "
        "over object_flip_every)"
    )
    if rss:
        lines.append(
            "* mem MB on the CPU: the whole process's RSS after the timing (imports included), not the "
            "solver's memory; buf MB: the solver's Warp arrays"
        )
    if spread:
        lines.append(
            f"note: a stage median above the total ({'; '.join(spread)}): the total is the median of the "
            "full steps, each stage the median of as many other, profiled steps; the gap is their spread"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Re-draw the plot (and print the table) from a results file; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", default=str(RESULTS), help="results file")
    parser.add_argument("--out", default="", help="PNG (default: the results file with .png)")
    args = parser.parse_args(argv)
    path = pathlib.Path(args.json)
    if not path.is_file():
        raise WbpError(f"{path}: no results file")
    rows = read_rows(path)
    out = pathlib.Path(args.out) if args.out else path.with_suffix(".png")
    plot_rows(rows, out)
    print(format_table(rows))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except WbpError as e:
        print(f"plot_iteration.py: error: {e}", file=sys.stderr)
        sys.exit(2)
