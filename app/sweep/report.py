"""DIR/report.md and its plots from a sweep's run files: success per grid point (Wilson 95 %
interval), error and coverage distributions, and the control paired with the treatment seed by seed.

Rates are over the runs that ended with a report (status ok); crashed, timed-out and failed runs
are counted beside them, never silently dropped.
"""

from __future__ import annotations

import math
import statistics
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display on a cluster node or in CI
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.stats import binomtest  # noqa: E402

from app.sweep.table import rows_of  # noqa: E402


def wilson(k: int, n: int) -> tuple[float, float]:
    """The 95 % Wilson score interval of k successes in n (nan for n = 0)."""
    if n == 0:
        return math.nan, math.nan
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    return float(ci.low), float(ci.high)


def _point(row: dict, grid_keys: list[str]) -> str:
    return ", ".join(f"{k}={row[k]}" for k in grid_keys) or "(no grid)"


def _label(point: str, arm: str) -> str:
    """A plot's tick: the grid values by their key's last name (one per line), then the arm."""
    return "\n".join([*(kv.rpartition(".")[2] for kv in point.split(", ")), arm])


def _values(rows: list[dict], key: str) -> list[float]:
    return [float(r[key]) for r in rows if r.get(key) is not None]


def _median(vals: list[float]) -> str:
    return f"{statistics.median(vals):.4g}" if vals else "-"


def groups(rows: list[dict], grid_keys: list[str]) -> dict[tuple[str, str], list[dict]]:
    out: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        out[(_point(r, grid_keys), r["arm"])].append(r)
    return dict(out)


def success_table(grouped: dict[tuple[str, str], list[dict]]) -> list[dict]:
    table = []
    for (point, arm), rows in grouped.items():
        ok = [r for r in rows if r["status"] == "ok"]
        k = sum(bool(r["success"]) for r in ok)
        low, high = wilson(k, len(ok))
        table.append({"point": point, "arm": arm, "runs": len(rows), "ok": len(ok), "success": k,
                      "rate": k / len(ok) if ok else math.nan, "low": low, "high": high,
                      "not_ok": {s: sum(r["status"] == s for r in rows) for s in ("crashed", "timeout", "error")},
                      "contacts": sum((r["collisions"] or 0) + (r["hole_falls"] or 0) for r in ok),
                      "loc_mean": _median(_values(ok, "localization_mean_m")),
                      "loc_max": max(_values(ok, "localization_max_m"), default=math.nan),
                      "coverage": _median(_values(ok, "coverage")), "iou": _median(_values(ok, "map_iou")),
                      "t90": _median(_values(ok, "t90_s")), "rtf": _median(_values(ok, "real_time_factor"))})
    return table


def paired(rows: list[dict], grid_keys: list[str]) -> list[dict]:
    """Per grid point: the treatment and the control on the same (scenario, seed), both ok."""
    by: dict[str, dict[tuple, dict[str, dict]]] = defaultdict(lambda: defaultdict(dict))
    for r in rows:
        if r["status"] == "ok":
            by[_point(r, grid_keys)][(r["scenario"], r["seed"])][r["arm"]] = r
    out = []
    for point, pairs in by.items():
        both = [(p["treatment"], p["control"]) for p in pairs.values() if len(p) == 2]
        if not both:
            continue
        only_t = sum(bool(t["success"]) and not c["success"] for t, c in both)
        only_c = sum(bool(c["success"]) and not t["success"] for t, c in both)
        contact = lambda r: (r["collisions"] or 0) + (r["hole_falls"] or 0)
        out.append({"point": point, "pairs": both, "n": len(both), "only_treatment": only_t, "only_control": only_c,
                    # exact McNemar: the discordant pairs split 50/50 if the layer made no difference
                    "p": binomtest(only_t, only_t + only_c).pvalue if only_t + only_c else 1.0,
                    "contacts_t": sum(contact(t) for t, _ in both), "contacts_c": sum(contact(c) for _, c in both),
                    "runs_contact_t": sum(contact(t) > 0 for t, _ in both),
                    "runs_contact_c": sum(contact(c) > 0 for _, c in both)})
    return out


def _plot_success(table: list[dict], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(max(4.0, 1.2 * len(table) + 2), 3.5))
    labels = [_label(t["point"], t["arm"]) for t in table]
    rates = [t["rate"] for t in table]
    err = [[t["rate"] - t["low"] for t in table], [t["high"] - t["rate"] for t in table]]
    ax.bar(range(len(table)), rates, yerr=err, capsize=4, color=["C0" if t["arm"] == "treatment" else "C1" for t in table])
    ax.set_xticks(range(len(table)), labels, fontsize=7, rotation=30, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (Wilson 95 %)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_boxes(grouped: dict, keys: list[tuple[str, str, float]], path: Path) -> None:
    """One box plot per (column, label, scale) across the groups."""
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.5), squeeze=False)
    names = [_label(p, a) for p, a in grouped]
    for ax, (key, label, scale) in zip(axes[0], keys):
        data = [[v * scale for v in _values([r for r in rows if r["status"] == "ok"], key)] for rows in grouped.values()]
        ax.boxplot([d if d else [math.nan] for d in data])
        ax.set_xticks(range(1, len(names) + 1), names, fontsize=7, rotation=30, ha="right")
        ax.set_ylabel(label)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_coverage_over_time(grouped: dict, records: dict[str, dict], path: Path) -> None:
    """Per group, the median and the 10 to 90 % band of the runs' coverage against exploration time
    (each run held at its last value after it ended)."""
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for (point, arm), rows in grouped.items():
        logs = [np.array(records[r["run_id"]]["coverage_log"]) for r in rows
                if r["status"] == "ok" and records[r["run_id"]].get("coverage_log")]
        if not logs:
            continue
        t = np.linspace(0.0, max(float(log[-1, 0]) for log in logs), 200)
        curves = np.array([np.interp(t, log[:, 0], log[:, 1]) for log in logs])
        line, = ax.plot(t, np.median(curves, axis=0), label=_label(point, arm).replace("\n", ", "))
        ax.fill_between(t, *np.percentile(curves, [10, 90], axis=0), color=line.get_color(), alpha=0.2)
    ax.set_xlabel("time since the exploration started [s]")
    ax.set_ylabel("coverage (median, 10 to 90 %)")
    ax.set_ylim(0, 1.02)
    if ax.lines:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_paired(pairs: list[dict], path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.8))
    contacts = lambda r: None if r["collisions"] is None else r["collisions"] + (r["hole_falls"] or 0)
    for p in pairs:
        for ax, value in zip(axes, (lambda r: r["coverage"], contacts)):
            # a pair where either arm has no figure (no exploration) is no point
            xy = [(value(c), value(t)) for t, c in p["pairs"] if value(c) is not None and value(t) is not None]
            ax.scatter([x for x, _ in xy], [y for _, y in xy], s=14, label=p["point"])
    for ax, what in zip(axes, ("coverage at end", "collisions + hole falls")):
        lim = max(1.0, *(ax.get_xlim()[1], ax.get_ylim()[1]))
        ax.plot([0, lim], [0, lim], "k:", lw=0.8)
        ax.set_xlabel(f"{what}, control (no UAV layer)")
        ax.set_ylabel(f"{what}, treatment")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(out: Path, records: dict[str, dict]) -> Path:
    """DIR/report.md and DIR/*.png from the run files; the path of the report."""
    columns, rows = rows_of(records)
    grid_keys = columns[4:columns.index("overrides")]
    grouped = groups(rows, grid_keys)
    table = success_table(grouped)
    pairs = paired(rows, grid_keys)
    lines = [f"# Sweep: {len(rows)} runs", "",
             f"Scenarios: {', '.join(sorted({r['scenario'] for r in rows}))}; "
             f"seeds: {len({r['seed'] for r in rows})}; grid: {', '.join(grid_keys) or 'none'}. "
             "Every row of results.csv holds what decided its run (scenario, seed, overrides, config hash).", "",
             "## Success per grid point", "",
             "Rates over the runs that ended with a report (ok); the interval is Wilson's at 95 %.", "",
             "| grid point | arm | runs | ok | crashed / timeout / error | success | rate [95 % CI] | contacts "
             "| loc. error median / max [cm] | coverage median | IoU median | t90 median [s] | RTF median |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for t in table:
        nk = t["not_ok"]
        loc_mean = "-" if t["loc_mean"] == "-" else f"{100 * float(t['loc_mean']):.2f}"
        lines.append(f"| {t['point']} | {t['arm']} | {t['runs']} | {t['ok']} | {nk['crashed']} / {nk['timeout']} / "
                     f"{nk['error']} | {t['success']} | {t['rate']:.2f} [{t['low']:.2f}, {t['high']:.2f}] | "
                     f"{t['contacts']} | {loc_mean} / {100 * t['loc_max']:.2f} | {t['coverage']} | {t['iou']} | "
                     f"{t['t90']} | {t['rtf']} |")
    lines += ["", "![success rate](success.png)", "", "## Distributions", "",
              "![localization and obstacle centre errors](errors.png)", "", "![coverage and IoU at end](coverage.png)", "",
              "![coverage over the exploration's time](coverage_over_time.png)", ""]
    _plot_success(table, out / "success.png")
    _plot_boxes(grouped, [("localization_mean_m", "localization mean error [cm]", 100.0),
                          ("localization_max_m", "localization max error [cm]", 100.0),
                          ("obstacles_center_error_m", "obstacle centre error [cm]", 100.0)], out / "errors.png")
    _plot_boxes(grouped, [("coverage", "coverage at end", 1.0), ("map_iou", "map IoU at end", 1.0)],
                out / "coverage.png")
    _plot_coverage_over_time(grouped, records, out / "coverage_over_time.png")
    if pairs:
        lines += ["## The UAV obstacle layer against the control (same scenario and seed)", "",
                  "Discordant pairs: one arm succeeded, the other did not; p is the exact McNemar test's.", "",
                  "| grid point | pairs | only treatment succeeded | only control succeeded | McNemar p "
                  "| contacts treatment / control | runs with a contact treatment / control |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {p['point']} | {p['n']} | {p['only_treatment']} | {p['only_control']} | {p['p']:.3g} | "
                  f"{p['contacts_t']} / {p['contacts_c']} | {p['runs_contact_t']} / {p['runs_contact_c']} |" for p in pairs]
        lines += ["", "![paired: treatment against control](paired.png)", ""]
        _plot_paired(pairs, out / "paired.png")
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines += ["## Runs without a report", "", "| scenario | seed | arm | grid point | status | error |",
                  "| --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {r['scenario']} | {r['seed']} | {r['arm']} | {_point(r, grid_keys)} | {r['status']} | "
                  f"{r['error']} |" for r in failed]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
