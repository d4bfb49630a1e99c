"""Statistics of a shard set (``acapkit inspect``): counts, labels, feature ranges, registration errors."""

from collections import Counter

import numpy as np

from acapkit.errors import InputError
from acapkit.shards.format import CHANNELS, SPLITS

#: Registration report keys whose distribution :func:`summarize` reports.
ERROR_KEYS = ("chamfer_mean", "hausdorff", "decode_error", "acap_roundtrip_mean", "acap_roundtrip_max")


def summarize(ds, skip_shards=(), feature_parts=4096):
    """Statistics of a shard set (what ``acapkit inspect`` prints).

    Parameters
    ----------
    ds : ShardSet
    skip_shards : collection of int     shards to leave out (e.g. those failing verification)
    feature_parts : int                 at most this many parts are read for the feature
                                        ranges (evenly spread; all when there are fewer)

    Returns
    -------
    dict with ``shapes, parts, nodes, split_counts, labels`` (full label -> parts),
    ``features`` (per channel min/max/mean and how many parts were read) and
    ``registration`` (per error key count/p50/p90/p99/max, inverted triangles total),
    ``unreadable`` (``[(file, reason)]``: shards that could not be read, left out).
    """
    skip = set(skip_shards)
    shards = [k for k in range(len(ds.manifest["shards"])) if k not in skip]
    total = sum(ds.manifest["shards"][k]["parts"] for k in shards)
    chosen = np.unique(np.linspace(0, total - 1, min(total, max(int(feature_parts), 1))).astype(np.int64))
    labels, reports, unreadable, kept = Counter(), [], [], []
    lo, hi, sums, read, seen = np.full(9, np.inf), np.full(9, -np.inf), np.zeros(9), 0, 0
    for k in shards:
        n = ds.manifest["shards"][k]["parts"]
        try:
            stats = _shard_stats(ds, k, chosen[(chosen >= seen) & (chosen < seen + n)] - seen)
        except (InputError, OSError) as exc:
            unreadable.append((ds.manifest["shards"][k]["file"], getattr(exc, "reason", str(exc))))
        else:
            kept.append(k)
            labels.update(stats["labels"])
            reports.extend(stats["reports"])
            lo, hi = np.minimum(lo, stats["min"]), np.maximum(hi, stats["max"])
            sums, read = sums + stats["sum"], read + stats["read"]
        seen += n
    split = Counter(ds.manifest["split"][sid] for k in kept for sid in ds.manifest["shards"][k]["shape_ids"])
    return {
        "shapes": sum(ds.manifest["shards"][k]["shapes"] for k in kept),
        "parts": sum(ds.manifest["shards"][k]["parts"] for k in kept),
        "nodes": sum(ds.manifest["shards"][k]["nodes"] for k in kept),
        "split_counts": {name: split.get(name, 0) for name in SPLITS},
        "labels": dict(sorted(labels.items(), key=lambda kv: (-kv[1], kv[0]))),
        "features": {
            "parts_read": read,
            "sampled": read < sum(ds.manifest["shards"][k]["parts"] for k in kept),
            "channels": {
                c: {"min": float(lo[j]), "max": float(hi[j]), "mean": float(sums[j] / read)}
                for j, c in enumerate(CHANNELS)
            }
            if read
            else {},  # fmt: skip
        },
        "registration": registration_stats(reports),
        "unreadable": unreadable,
    }


def _shard_stats(ds, k, rows):
    """One shard's labels, registration reports and the feature ranges of ``rows``."""
    d = ds._shard(k).d
    lo, hi, sums = np.full(9, np.inf), np.full(9, -np.inf), np.zeros(9)
    for block in np.split(rows, np.flatnonzero(np.diff(rows) != 1) + 1) if len(rows) else []:
        for start in range(int(block[0]), int(block[-1]) + 1, 64):  # a run of rows: one read per 64
            f = d["features"][start : min(start + 64, int(block[-1]) + 1)].astype(np.float64)
            lo, hi = np.minimum(lo, f.min(axis=(0, 1))), np.maximum(hi, f.max(axis=(0, 1)))
            sums += f.mean(axis=1).sum(axis=0)
    return {
        "labels": Counter(ds._shard(k).label),
        "reports": [report for shape in ds._shard(k).all_json() for report in shape["registration"]],
        "min": lo, "max": hi, "sum": sums, "read": len(rows),
    }  # fmt: skip


def registration_stats(reports):
    """Distribution of the registration errors over parts.

    Parameters
    ----------
    reports : list of dict     one registration report per part

    Returns
    -------
    dict: per key of :data:`ERROR_KEYS` present, ``count, p50, p90, p99, max``;
    ``inverted_triangles``: ``count, total, parts_with_any``; ``min_det``: ``count, min``;
    ``folded`` (parts whose registration report flags a fold): ``count, parts``.
    """
    out = {}
    for key in ERROR_KEYS:
        values = [float(r[key]) for r in reports if _is_number(r.get(key))]
        if values:
            p50, p90, p99 = np.percentile(values, [50, 90, 99])
            out[key] = {"count": len(values), "p50": float(p50), "p90": float(p90), "p99": float(p99),
                        "max": max(values)}  # fmt: skip
    inverted = [int(r["inverted_triangles"]) for r in reports if _is_number(r.get("inverted_triangles"))]
    if inverted:
        out["inverted_triangles"] = {"count": len(inverted), "total": sum(inverted),
                                     "parts_with_any": sum(x > 0 for x in inverted)}  # fmt: skip
    min_det = [float(r["min_det"]) for r in reports if _is_number(r.get("min_det"))]
    if min_det:
        out["min_det"] = {"count": len(min_det), "min": min(min_det)}
    folded = [bool(r["folded"]) for r in reports if isinstance(r.get("folded"), bool)]
    if folded:
        out["folded"] = {"count": len(folded), "parts": sum(folded)}
    return out


def _is_number(value):
    return isinstance(value, (int, float)) and not isinstance(value, bool)
