"""Run reports: ``summary.json``, ``summary.csv`` and a browsable ``index.html`` contact sheet.

``index.html`` works from the file system with no network: the instances' data is embedded in
it once as JSON, the page's script and the vendored three.js viewer are copied into
``OUT/viewer/`` (from the package's ``fitting/viewer``), and each instance's GLB reaches the
viewer through a classic script (``instances/<id>.glb.js``, :func:`glb_script`).
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
from pathlib import Path

import numpy as np

from bodymodels.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text

__all__ = [
    "aggregate_metrics",
    "glb_script",
    "numeric_fields",
    "page_data",
    "plausibility_summary",
    "write_reports",
]

#: Folder of the per-instance files inside a run's output folder.
INSTANCE_DIR = "instances"

_COLUMNS = ("iou", "pck@0.1", "pck@0.15", "kp_err_px", "holdout_pck@0.15")


def aggregate_metrics(records: list[dict]) -> dict:
    """Counts and mean metrics over the successful instances (NaNs ignored), per class too."""
    ok = [r for r in records if r.get("status") == "ok"]
    agg: dict = {"instances": len(records), "ok": len(ok), "failed": len(records) - len(ok)}

    def means(rs: list[dict]) -> dict:
        out = {}
        for c in _COLUMNS:
            vals = [r["metrics"].get(c) for r in rs]
            vals = [v for v in vals if v is not None and math.isfinite(v)]
            out[c] = float(np.mean(vals)) if vals else None
        return out

    agg.update(means(ok))
    agg["plausibility"] = plausibility_summary(ok)
    classes = sorted({r.get("class") or "unknown" for r in ok})
    agg["per_class"] = {
        c: {
            "ok": sum(1 for r in ok if r.get("class") == c),
            **means([r for r in ok if r.get("class") == c]),
        }
        for c in classes
    }
    return agg


#: Plausibility fields of the quality record (fitting.plausibility) aggregated by mean/max.
_PLAUSIBILITY = (
    "limit_violations",
    "limit_worst_deg",
    "spine_lateral_deg",
    "spine_torsion_deg",
    "paw_plane_pct",
    "ground_elevation_deg",
)
#: Fields whose minimum is reported too (a signed angle: both ends are implausible).
_PLAUSIBILITY_MIN = ("ground_elevation_deg",)
#: Counts reported beside them: fits beyond these values (the pseudo-label defaults).
_PLAUSIBILITY_COUNTS = {"limit_worst_deg": 5.0, "spine_lateral_deg": 30.0}


def plausibility_summary(records: list[dict]) -> dict:
    """Mean and max of each plausibility field over ``records`` (their ``quality``; NaNs and
    missing values ignored), how many fits exceed 5 deg over a joint limit and 30 deg of spine
    lateral bending, and the count of each chosen posture and fitted ear carriage."""
    out: dict = {}
    for f in _PLAUSIBILITY:
        vals = [(r.get("quality") or {}).get(f) for r in records]
        vals = [float(v) for v in vals if isinstance(v, int | float) and math.isfinite(v)]
        out[f] = {
            "mean": float(np.mean(vals)) if vals else None,
            "max": float(np.max(vals)) if vals else None,
            "n": len(vals),
        }
        if f in _PLAUSIBILITY_MIN:
            out[f]["min"] = float(np.min(vals)) if vals else None
        if f in _PLAUSIBILITY_COUNTS:
            out[f][f"over_{_PLAUSIBILITY_COUNTS[f]:g}"] = sum(
                v > _PLAUSIBILITY_COUNTS[f] for v in vals
            )
    postures = [(r.get("quality") or {}).get("posture") or "" for r in records]
    out["posture"] = {p: postures.count(p) for p in sorted(set(postures)) if p}
    ears = [(r.get("quality") or {}).get("ear_carriage") or "" for r in records]
    if any(ears):
        out["ear_carriage"] = {e: ears.count(e) for e in sorted(set(ears)) if e}
    return out


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def write_reports(out: Path, records: list[dict]) -> dict:
    """Write the three run reports into ``out``; returns the aggregate metrics."""
    agg = aggregate_metrics(records)
    atomic_write_json(out / "summary.json", {"aggregate": agg, "instances": records_brief(records)})
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["id", "image", "class", "status", "reason", *_COLUMNS])
    for r in records:
        m = r.get("metrics", {})
        w.writerow(
            [
                r["id"],
                r.get("image", ""),
                r.get("class") or "",
                r["status"],
                r.get("reason", ""),
                *(_fmt(m.get(c)) for c in _COLUMNS),
            ]
        )
    atomic_write_text(out / "summary.csv", buf.getvalue())
    _copy_viewer(out)
    atomic_write_text(out / "index.html", _html(records, agg))
    return agg


def records_brief(records: list[dict]) -> list[dict]:
    """The per-instance part of ``summary.json`` (id, image, class, status, reason, metrics,
    files relative to the output folder)."""
    return [
        {
            "id": r["id"],
            "image": r.get("image", ""),
            "class": r.get("class"),
            "status": r["status"],
            "reason": r.get("reason", ""),
            "metrics": r.get("metrics", {}),
            "files": {k: f"instances/{v}" for k, v in r.get("files", {}).items()},
        }
        for r in records
    ]


#: Package folder of the page's scripts (fitting/viewer), copied into every report folder.
VIEWER_DIR = Path(__file__).resolve().parent / "viewer"
#: Files of that folder the page needs: its script, its style, the bundled three.js viewer
#: (loaded when a 3D view is first opened) and the viewer's licence.
VIEWER_FILES = ("page.js", "page.css", "demr-viewer.js", "LICENSE-three.txt")
#: Global function a ``<id>.glb.js`` file calls with its GLB (see :func:`glb_script`).
GLB_CALLBACK = "demrGlb"


def glb_script(name: str, glb: bytes) -> str:
    """A classic script handing a GLB's bytes to the page: ``demrGlb(name, base64)``.

    Pages opened from the file system may not ``fetch`` files (Chromium gives them origin
    null), but they may load classic ``<script src>``: so the page's viewer gets each GLB
    through one of these, loaded only when that instance's 3D view is opened.
    """
    return f"{GLB_CALLBACK}({json.dumps(name)}, {json.dumps(base64.b64encode(glb).decode())});\n"


def numeric_fields(record: dict) -> dict[str, float | None]:
    """Every numeric field of a record's ``metrics`` then ``quality`` (booleans excluded;
    non-finite values as None), by name; a quality field whose name a metric already has is
    ``quality.<name>``."""
    out: dict[str, float | None] = {}
    for section in ("metrics", "quality"):
        for k, v in (record.get(section) or {}).items():
            if isinstance(v, bool) or not isinstance(v, int | float):
                continue
            name = k if k not in out else f"{section}.{k}"
            out[name] = float(v) if math.isfinite(v) else None
    return out


def page_data(records: list[dict], agg: dict) -> dict:
    """The JSON the page embeds: the field names, the aggregate and one brief per instance."""
    briefs, fields = [], {}
    for r in records:
        vals = numeric_fields(r)
        fields.update(dict.fromkeys(vals))
        briefs.append(
            {
                "id": r["id"],
                "class": r.get("class") or "unknown",
                "status": r["status"],
                "reason": r.get("reason", ""),
                "image": r.get("image", ""),
                "files": {k: f"{INSTANCE_DIR}/{v}" for k, v in r.get("files", {}).items()},
                "values": vals,
            }
        )
    agg = {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in agg.items()}
    return {"fields": list(fields), "aggregate": agg, "instances": briefs}


def _copy_viewer(out: Path) -> None:
    dest = out / "viewer"
    dest.mkdir(parents=True, exist_ok=True)
    for name in VIEWER_FILES:
        data = (VIEWER_DIR / name).read_bytes()
        target = dest / name
        if not target.is_file() or target.read_bytes() != data:
            atomic_write_bytes(target, data)


def _html(records: list[dict], agg: dict) -> str:
    """The contact sheet: a static shell; ``viewer/page.js`` draws the cards from the JSON
    embedded once (sorting, filtering, paging, lazy thumbnails, the 3D viewer)."""
    data = json.dumps(page_data(records, agg), separators=(",", ":"), allow_nan=False)
    data = data.replace("</", "<\\/")  # a record's text cannot close the script element
    head = " · ".join(
        f"{k}: {_fmt(v)}" for k, v in agg.items() if k not in ("per_class", "plausibility")
    )
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>DeMR fits</title>"
        "<link rel='stylesheet' href='viewer/page.css'></head><body>"
        f"<header><h1>DeMR fits</h1><p id='summary'>{html.escape(head)}</p>"
        "<p class='legend'>Each instance: the overlay, then the mesh from the camera, from the "
        "side (camera at the left) and from above (camera below), at one scale; green lines: "
        "the input keypoints' camera rays, red: fitted 3D keypoints, blue: the paws' plane; "
        "blue body: the mimic (other class). <b>3D</b> opens a view you turn with the mouse."
        "</p><form id='controls'></form></header><main id='cards'></main>"
        "<nav id='pager'></nav><div id='viewer' hidden></div>"
        f"<script id='demr-data' type='application/json'>{data}</script>"
        "<script src='viewer/page.js'></script></body></html>\n"
    )
