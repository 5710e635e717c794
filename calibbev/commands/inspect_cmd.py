"""``calibbev inspect LOG.mcap``: the inventory of an MCAP log and how its sensors synchronise.

Exit codes: 0 when the log was read whole; 1 when it is damaged but messages were salvaged (the report says how
many); 2 (from the CLI's error handler) when it cannot be read at all, with the reason on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from calibbev.cli import command


def _configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", help="MCAP file")
    p.add_argument("--rig", help="rig JSON; default: the rig embedded in the log, else one drafted from it")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    p.add_argument("--tolerance-ms", type=float, default=None,
                   help="fixed sync tolerance in ms (default: pair by the sweep timing estimated from the log)")
    p.add_argument("--sweep-stamp", choices=("auto", "start", "end", "middle"), default="auto",
                   help="what a sweep's stamp marks (default auto: per-point times, else log times, else end)")
    p.add_argument("--reference-lidar", help="LiDAR sensor id to sync on (default: the rig's first LiDAR)")
    p.add_argument("--all-cameras", action="store_true",
                   help="count only frames that have every camera as synced (default: a frame keeps its cameras)")
    p.add_argument("--max-frames", type=int, help="stop the sync after this many frames")
    p.add_argument("--decode", action="store_true",
                   help="also decode every synced image and cloud and read the odometry (slower; finds corrupt "
                        "pixel data)")
    p.add_argument("--odometry-frame", default=None,
                   help="fixed frame of the odometry (--decode; default: odom, map, earth or world above the rig's "
                        "base frame, else the tf tree's root)")


def _sync_info(log: Any, rig_path: str | None) -> tuple[Any, str | None, list[str]]:
    """(rig, where it came from, notes)."""
    from calibbev.data.mcap_rig import draft_rig_from_log
    from calibbev.errors import CalibBEVError, CorruptFileError
    from calibbev.rig import Rig

    notes: list[str] = []
    if rig_path:
        return Rig.load(rig_path), "file", notes
    try:
        rig = log.embedded_rig()
    except CorruptFileError as exc:
        notes.append(f"embedded rig unusable: {exc.message}")
        rig = None
    if rig is not None:
        return rig, "embedded", notes
    try:
        rig = draft_rig_from_log(log)
    except CalibBEVError as exc:
        notes.append(f"no rig given, none embedded, and none could be drafted: {exc.message}")
        return None, None, notes
    notes.extend(rig.metadata.get("draft_notes", []))
    return rig, "drafted", notes


def inspect_log(path: str, rig_path: str | None = None, *, tolerance_ms: float | None = None,
                reference_lidar: str | None = None, allow_partial: bool = True, max_frames: int | None = None,
                decode: bool = False, sweep_stamp: str = "auto", odometry_frame: str | None = None) -> dict[str, Any]:
    """The ``--json`` document: ``topics``, ``start_ns``, ``end_ns``, ``sensors_matched``, ``frames_synced``,
    ``skipped`` plus ``summary_present``, ``warnings``, ``notes``, ``rig_source``, ``inventory`` and ``sync``."""
    import warnings as _warnings

    from calibbev.data.mcap_frames import SyncOptions, iter_frames, sync
    from calibbev.data.mcap_log import McapSalvageWarning, open_log

    log = open_log(path)
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore", McapSalvageWarning)  # the warnings are reported in the document
        inv = log.inventory()
        rig, source, notes = _sync_info(log, rig_path)
        report = None
        if rig is not None and not rig.lidars:
            notes.append(f"rig {rig.name!r} has no LiDAR: nothing to synchronise on")
        elif rig is not None:
            opt = SyncOptions(tolerance_ns=None if tolerance_ms is None else round(tolerance_ms * 1e6),
                              reference_lidar=reference_lidar, allow_partial=allow_partial, max_frames=max_frames,
                              attach_gt_rig=False, sweep_stamp=sweep_stamp, odometry_frame=odometry_frame)
            if decode:
                for _ in iter_frames(log, rig, opt):
                    pass
                report = log.sync_report
            else:
                report = sync(log, rig, opt)
    warnings_ = list(inv.warnings)
    if report is not None:
        warnings_ += [w for w in report.warnings if w not in warnings_]
    doc: dict[str, Any] = {
        "topics": [{"name": t.name, "schema": t.schema, "encoding": t.message_encoding, "count": t.count}
                   for t in inv.topics],
        "start_ns": inv.start_ns,
        "end_ns": inv.end_ns,
        "sensors_matched": report.sensors_matched if report else {},
        "frames_synced": report.frames_synced if report else 0,
        "skipped": report.skipped if report else {"sweeps": {}, "images": {}},
        "summary_present": inv.summary_present,
        "complete": inv.complete and (report.complete if report else True),
        "warnings": warnings_,
        "notes": notes,
        "rig_source": source,
        "rig_name": rig.name if rig is not None else None,
        "inventory": inv.to_dict(),
        "sync": report.to_dict() if report else None,
    }
    return doc


def _timing_words(sync: dict[str, Any]) -> str:
    """How images were paired with sweeps, in words."""
    t = sync.get("timing") or {}
    if t.get("stamp_marks") == "fixed" or t.get("period_ms") is None:
        why = "" if t.get("stamp_marks_source") != "unknown_period" else " (one sweep: no period to estimate)"
        return f"nearest stamp within {t.get('window_ms', 0):g} ms{why}"
    return (f"sweep period {t['period_ms']:g} ms, stamp marks the sweep's {t['stamp_marks']} "
            f"({t['stamp_marks_source'].replace('_', ' ')}), each sensor within {t['window_ms']:g} ms of its "
            f"expected offset")


def _print_tables(doc: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console(file=sys.stdout, width=160)
    inv = doc["inventory"]
    dur = inv["duration_s"]
    title = (f"{inv['path']}  ({inv['size_bytes'] / 1e6:.1f} MB, profile {inv['profile'] or '-'}, "
             f"{inv['message_count']} messages, {dur:.2f} s, "
             f"summary {'yes' if doc['summary_present'] else 'no (streamed)'})")
    t = Table(title=title)
    for col in ("topic", "schema", "encoding", "messages", "kind"):
        t.add_column(col, justify="right" if col == "messages" else "left")
    for tp in inv["topics"]:
        t.add_row(tp["name"], tp["schema"], tp["encoding"], str(tp["count"]), tp["kind"] or "")
    con.print(t)
    sync = doc["sync"]
    if sync is None:
        con.print(f"frames synced: 0 (no rig: {'; '.join(doc['notes']) or 'none given'})")
    else:
        s = Table(title=f"sync on {sync['reference_lidar']} (rig {doc['rig_name']!r}, {doc['rig_source']}), "
                        f"{_timing_words(sync)}")
        for col in ("sensor", "topic", "matched by", "messages", "offset ms (median)", "spread ms", "max |dt| ms",
                    "missing"):
            s.add_column(col)
        offs = sync["offsets_ms"]
        for sid, m in sync["sensors_matched"].items():
            o = offs.get(sid, {})
            s.add_row(sid, m["topic"], m["by"], str(m["messages"]), str(o.get("median", "")),
                      str(o.get("spread", "")), str(o.get("max", "")), str(sync["missing"].get(sid, "")))
        for sid, why in sync["sensors_unmatched"].items():
            if sid not in sync["sensors_matched"]:
                s.add_row(sid, "-", "unmatched", "0", "", "", "", why)
        con.print(s)
        con.print(f"frames synced: [bold]{sync['frames_synced']}[/bold] of {sync['sweeps_seen']} sweeps "
                  f"({sync['sweeps_skipped']} skipped)")
        for group in ("sweeps", "images", "cameras"):
            for reason, n in sync["skipped"][group].items():
                con.print(f"  skipped {group[:-1]}: {reason} x{n}")
        if sync["odometry_chain"]:
            con.print(f"odometry: {sync['odometry_chain']} ({sync['odometry_samples']} samples); "
                      f"{sync['frames_with_motion']} frames with the rig's motion to each camera")
        for n in doc["notes"]:
            con.print(f"note: {n}")
    for w in doc["warnings"]:
        con.print(f"[yellow]warning:[/yellow] {w}")


@command("inspect", "print an MCAP log's topics and how its sensors synchronise", _configure)
def run(args: argparse.Namespace) -> int:
    doc = inspect_log(args.log, args.rig, tolerance_ms=args.tolerance_ms, reference_lidar=args.reference_lidar,
                      allow_partial=not args.all_cameras, sweep_stamp=args.sweep_stamp, max_frames=args.max_frames,
                      decode=args.decode, odometry_frame=args.odometry_frame)
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        _print_tables(doc)
    if not doc["complete"]:
        print(f"calibbev inspect: {args.log} is damaged: {doc['warnings'][0] if doc['warnings'] else 'see report'}",
              file=sys.stderr)
        return 1
    return 0
