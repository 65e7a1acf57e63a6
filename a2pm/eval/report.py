"""Text and Markdown tables of evaluation results."""

from __future__ import annotations

import math

__all__ = ["summary_columns", "pair_columns", "format_table", "summary_table", "pairs_table"]


def summary_columns(result: dict) -> list[tuple[str, str]]:
    """(key, heading) of the summary figures worth a column, for this result's kind."""
    kind, s = result["kind"], result["summary"]
    if kind in ("pose", "rectified"):
        cols = [("auc5", "AUC@5"), ("auc10", "AUC@10"), ("auc20", "AUC@20")]
        if kind == "rectified":
            cols.append(("share_dy_lt1", "|dy|<1px %"))
        if "mma3" in s:
            cols += [("mma3", "MMA@3"), ("mma5", "MMA@5"), ("mma7", "MMA@7")]
        cols.append(("n_failed", "failed"))
    elif kind == "homography":
        cols = [("median_transfer_px", "median transfer px"),
                ("median_corner_px", "corner px (graffiti)"), ("n_failed", "failed")]
    else:
        cols = [("median_epi_px", "median epi px"), ("share_lt1", "<1px %"), ("share_lt2", "<2px %"),
                ("n_failed", "failed")]
    return cols + AREA_COLUMNS


#: area-method figures, shown (as "-" for plain matching) whenever a table mixes both
AREA_COLUMNS = [("areas_per_pair", "areas/pair"), ("aor", "AOR %"), ("amp60", "AMP@0.6 %"),
                ("acr", "ACR %")]


def pair_columns(kind: str) -> list[tuple[str, str]]:
    if kind in ("pose", "rectified"):
        cols = [("err_R", "err R"), ("err_t", "err t"), ("err_pose", "err pose")]
        return cols + ([("share_dy_lt1", "|dy|<1")] if kind == "rectified" else [])
    if kind == "homography":
        return [("transfer_px", "transfer px"), ("corner_px", "corner px")]
    return [("epi_px", "epi px")]


def fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isinf(value):
            return "inf"
        if math.isnan(value):
            return "-"
        return f"{value:.2f}"
    return str(value)


def format_table(headers: list[str], rows: list[list], markdown: bool = False) -> str:
    cells = [[fmt(c) for c in row] for row in rows]
    if markdown:
        lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in cells]
        return "\n".join(lines)
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h)
              for i, h in enumerate(headers)]
    def line(r):
        return "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([line(headers), line(["-" * w for w in widths])] + [line(r) for r in cells])


def summary_table(results: list[dict], markdown: bool = False, label: str = "matcher") -> str:
    """One row per result (same set), the kind's summary figures and ms per pair."""
    cols = summary_columns(results[0])
    if all("areas_per_pair" not in r["summary"] for r in results):
        cols = [c for c in cols if c not in AREA_COLUMNS]
    headers = [label, "area", "size", *(h for _, h in cols), "ms/pair"]
    rows = [[r["matcher"], r["area"], r["size"], *(r["summary"].get(k) for k, _ in cols),
             1000.0 * r["seconds_per_pair"]] for r in results]
    return format_table(headers, rows, markdown)


def pairs_table(result: dict, markdown: bool = False) -> str:
    cols = pair_columns(result["kind"])
    headers = ["pair", "matches", *(h for _, h in cols)]
    extra = [("mma3", "MMA@3")] if result["pairs"] and "mma3" in result["pairs"][0] else []
    headers += [h for _, h in extra]
    rows = [[p["id"], p["n_matches"], *(p.get(k) for k, _ in cols), *(p.get(k) for k, _ in extra)]
            for p in result["pairs"]]
    return format_table(headers, rows, markdown)
