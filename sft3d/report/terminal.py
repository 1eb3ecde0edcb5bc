"""Rich rendering of status and inspect results (the data comes from the library, the looks from here)."""

from __future__ import annotations

import datetime as dt
import json

from rich.console import Console
from rich.table import Table

STATE_STYLE = {"FRESH": "green", "CORRUPT": "bold red", "PARTIAL": "yellow", "STALE": "red", "MISSING": "dim"}
MAX_ROWS = 25


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return json.dumps(v, sort_keys=True)
    return str(v)


def print_status(console: Console, rows) -> None:
    t = Table(title="pipeline status")
    for col in ("stage", "state", "fingerprint"):
        t.add_column(col, no_wrap=True)
    t.add_column("cause / path", overflow="fold")  # a path is shown whole, folded, never cut
    for r in rows:
        style = STATE_STYLE.get(r.state, "")
        detail = "; ".join(r.causes) if r.causes else r.path
        t.add_row(r.stage, f"[{style}]{r.label()}[/{style}]", r.fingerprint, detail)
    console.print(t)


def verify_lines(checks) -> list[str]:
    """``sft3d verify``: one line per damaged unit, then per stage what was checked and the fix."""
    lines = []
    for c in checks:
        for d in c.damaged:
            lines.append(f"{c.stage} {d.unit or '(manifest)'}: DAMAGED: {'; '.join(d.problems)}")
        for unit, causes in sorted(c.stale.items()):
            lines.append(f"{c.stage} {unit}: STALE: {'; '.join(causes)}")
        state = f"{len(c.damaged)} damaged" if c.damaged else "intact"
        note = f", {len(c.undigested)} without digests (written before they were recorded)" if c.undigested else ""
        if c.inputs_checked:
            note += f", {len(c.stale)} stale (inputs or upstream changed)" if c.stale else ", inputs unchanged"
        lines.append(f"{c.stage}: {c.checked} unit(s) checked, {state}{note}  {c.path}")
        if c.damaged:
            lines.append(f"{c.stage}: recompute the damaged units with `{c.redo_command()}` (same dataset options)")
        if c.stale:
            lines.append(f"{c.stage}: `sft3d run {c.stage}` recomputes the stale units (same dataset options)")
    if not checks:
        lines.append("nothing to verify: no artifacts for the current configuration")
    return lines


def _kv_table(title: str, mapping: dict) -> Table:
    t = Table(title=title, show_header=False)
    t.add_column("key", style="bold")
    t.add_column("value")
    for k, v in mapping.items():
        t.add_row(str(k), _fmt(v))
    return t


def _rows_table(title: str, rows: list[dict], columns: list[str]) -> Table:
    t = Table(title=title + (f" (first {MAX_ROWS} of {len(rows)}; --json for all)" if len(rows) > MAX_ROWS else ""))
    for c in columns:
        t.add_column(c)
    for r in rows[:MAX_ROWS]:
        t.add_row(*(_fmt(r.get(c, "")) for c in columns))
    return t


def print_inspect(console: Console, info: dict) -> None:  # noqa: C901
    manifest = info.get("manifest") or {}
    inputs = info.get("inputs", {})
    head = {
        "stage": info["stage"] + (f" ({info['description']})" if info.get("description") else ""),
        "fingerprint": info["fingerprint"],
        "path": info["path"],
        "state": "complete" if info["complete"] else f"incomplete ({info['units_done']} units done)",
        "code version": inputs.get("code_version"),
        "dataset": inputs.get("dataset"),
        "upstream": inputs.get("upstream") or "-",
    }
    if manifest:
        head["committed"] = dt.datetime.fromtimestamp(manifest["committed"]).isoformat(timespec="seconds")
        head["units"] = manifest.get("n_units")
        head["unit wall time (s)"] = manifest.get("total_unit_wall_s")
        head["versions"] = ", ".join(f"{k} {v}" for k, v in manifest.get("versions", {}).items())
    console.print(_kv_table("artifact", head))
    console.print(_kv_table("parameters", inputs.get("params", {})))
    if manifest.get("summary"):
        flat = {}
        for k, v in manifest["summary"].items():
            if isinstance(v, dict):
                flat.update({f"{k}.{kk}": vv for kk, vv in v.items()})
            else:
                flat[k] = v
        console.print(_kv_table("summary", flat))
    if manifest.get("skipped"):
        console.print(_rows_table("skipped inputs", manifest["skipped"], ["file", "problem"]))
    unit_rows = []
    for u, rec in info["units"].items():
        stats = {k: v for k, v in rec.get("stats", {}).items() if not isinstance(v, (dict, list))}
        unit_rows.append({"unit": u, "wall_s": rec.get("timing", {}).get("wall_s"), **stats})
    if unit_rows:
        cols = ["unit", "wall_s"] + [c for c in unit_rows[0] if c not in ("unit", "wall_s")]
        console.print(_rows_table("units", unit_rows, cols))
    if info["arrays"]:
        console.print(_rows_table("arrays", info["arrays"], ["unit", "file", "array", "shape", "dtype", "chunks"]))
    if info["tables"]:
        rows = [{**t, "schema": ", ".join(f"{k}: {v}" for k, v in t["schema"].items())} for t in info["tables"]]
        console.print(_rows_table("tables", rows, ["unit", "file", "rows", "schema"]))
    for name, table in (info.get("extra") or {}).items():
        # every stage statistic is a table given as columns of equal length
        cols = list(table)
        rows = [dict(zip(cols, vals)) for vals in zip(*table.values())]
        console.print(_rows_table(name.replace("_", " "), rows, cols))


def print_eval(console: Console, result) -> None:
    s = result.summary()

    def f(v):
        return "n/a" if v is None else f"{100 * v:.1f}"

    t = Table(title=f"association scores ×100 — {s['source']}")
    t.add_column("", style="bold")
    for col in ("S_assoc^temp", "IoU*", "S_assoc", "GT instances"):
        t.add_column(col, justify="right")
    t.add_row("unfiltered", f(s["s_assoc_temp"]), f(s["iou_star"]), f(s["s_assoc"]), str(s["n_gt"]))
    t.add_row(
        "filtered (>50 points)",
        f(s["s_assoc_temp_filtered"]),
        f(s["iou_star_filtered"]),
        f(s["s_assoc_filtered"]),
        str(s["n_gt_filtered"]),
    )
    console.print(t)
    console.print(f"{s['n_scans']} scans; table: {s['table']}")


def print_comparison(console: Console, comparison) -> None:
    """Each score of a prediction beside the same score of a reference labeling, and their ratio."""
    a, b, r = comparison.pred.summary(), comparison.ref.summary(), comparison.ratios()

    def f(v):
        return "n/a" if v is None else f"{100 * v:.1f}"

    t = Table(title=f"{a['source']}  against  {b['source']}  (scores ×100)")
    for col, just in (
        ("", "left"),
        ("metric", "left"),
        ("prediction", "right"),
        ("against", "right"),
        ("ratio", "right"),
    ):
        t.add_column(col, justify=just)  # type: ignore[arg-type]
    names = {"s_assoc_temp": "S_assoc^temp", "iou_star": "IoU*", "s_assoc": "S_assoc"}
    for scope, suffix in (("unfiltered", ""), ("filtered (>50 points)", "_filtered")):
        for i, (key, name) in enumerate(names.items()):
            k = key + suffix
            ratio = "n/a" if r[k] is None else f"{r[k]:.2f}×"
            t.add_row(scope if i == 0 else "", name, f(a[k]), f(b[k]), ratio)
    console.print(t)
    console.print(f"{a['n_scans']} scans; tables: {a['table']}, {b['table']}")


def print_pseudolabel_summary(console: Console, s: dict) -> None:
    t = Table(title="pseudo-labels")
    for col in ("scans", "windows", "segments (window-local)", "tracks after linking", "links"):
        t.add_column(col, justify="right")
    t.add_row(*(str(s[k]) for k in ("scans", "windows", "segments", "tracks", "links")))
    console.print(t)
    c = Table(title="cost per stage (summed over units)")
    for col in ("stage", "units", "wall s", "peak RSS MB"):
        c.add_column(col, justify="right" if col != "stage" else "left")
    for name, v in s["stages"].items():
        c.add_row(name, str(v["units"]), f"{v['unit_wall_s']:.1f}", f"{v['peak_rss_mb']:.0f}")
    console.print(c)
    if "scores" in s:
        sc = s["scores"]
        q = Table(title="against ground truth (×100)")
        for col in ("S_assoc^temp", "IoU*", "S_assoc", "GT instances"):
            q.add_column(col, justify="right")
        q.add_row(
            *(("n/a" if sc[k] is None else f"{100 * sc[k]:.1f}") for k in ("s_assoc_temp", "iou_star", "s_assoc")),
            str(sc["n_gt"]),
        )
        console.print(q)
    e = s["exported"]
    console.print(f"exported {e['files']} .{e['format']} files to {e['folder']}/<sequence>/<scan>.{e['format']}")


def synth_summary_lines(summary: dict) -> list[str]:
    lines = [f"warning: {note}" for note in summary["notes"]]  # fewer objects than asked, none placed, …
    rejected = ", ".join(f"{k} {v}" for k, v in summary["rejected"].items() if v)
    lines.append(
        f"synth ({summary['mode']} mode): {summary['n_accepted']} of {summary['n_sampled']} tried objects placed in "
        f"{summary['n_sequences']} sequence(s), {summary['objects_per_scan']:.1f} per scan, "
        f"{100 * summary['synthetic_point_share']:.1f} % of the points pasted; rejected: {rejected or 'none'}"
    )
    lines.append(f"synth: {summary['path']}  (sft3d export synth --out DIR writes SemanticKITTI trees)")
    if summary.get("exported"):
        ex = summary["exported"]
        lines.append(f"synth: exported {ex['files']} .seg files and {ex['tree_scans']} tree scans under {ex['folder']}")
    return lines
