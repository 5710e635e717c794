"""``calibbev-client``: submit calibration jobs and manage rigs from the command line.

    calibbev-client submit --rig rig.json --log drive.mcap --wait --out result/
    calibbev-client status JOB_ID
    calibbev-client result JOB_ID --out result/
    calibbev-client rigs list | get ID | put ID rig.json | import FILE --format F | export ID --format F

The server is ``--url`` (default ``$CALIBBEV_URL`` or http://127.0.0.1:8000), the key ``--api-key`` (default
``$CALIBBEV_API_KEY``). Exit codes: 0 success, 1 the job failed or was cancelled, 2 an error answer or no connection,
3 a timeout while waiting.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from calibbev_client import models as m
from calibbev_client.client import Client
from calibbev_client.errors import CalibBEVClientError, JobTimeoutError


def _print_json(obj: Any) -> None:
    if hasattr(obj, "model_dump"):
        obj = obj.model_dump(mode="json")
    print(json.dumps(obj, indent=2, sort_keys=False))


def _load_json(path: str) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SystemExit(f"calibbev-client: cannot read {path}: {exc}") from None
    if not isinstance(data, dict):
        raise SystemExit(f"calibbev-client: {path} must hold a JSON object")
    return data


def _job_line(job: m.Job) -> str:
    extra = f", error: {job.error.get('detail')}" if job.error else ""
    return (f"{job.id}  {job.state:<9} stage={job.stage} progress={job.progress:.0%} attempts={job.attempts}/"
            f"{job.max_attempts}{extra}")


def _print_result(res: m.CalibrationResult) -> None:
    print(f"rig {res.rig_name}: {len(res.lidars)} LiDAR(s), model {res.model.id} ({res.model.preset}), "
          f"{res.frames_total} frames read")
    for lid in res.lidars:
        t, d, b = lid.translation, lid.delta_from_prior, lid.bound
        bound = f"; within {b.rot_deg:.2f} deg / {b.trans_m:.3f} m" if b is not None else ""
        print(f"  {lid.lidar_id}: {(lid.verdict or 'no verdict').upper()}: t = ({t.x:+.4f}, {t.y:+.4f}, {t.z:+.4f}) m, "
              f"change vs prior {d.rot_deg:.3f} deg / {d.trans_m:.4f} m{'  DRIFT' if lid.drift else ''}{bound}; "
              f"{lid.frames_used} frames used")
        if lid.verdict_reason:
            print(f"    {lid.verdict_reason}")
        for cam in lid.cameras:
            print(f"    {cam.camera_id:<20} {cam.status:<17} {cam.points_in_view:>7} pts  coverage {cam.coverage:.2f}")
    for w in res.warnings:
        print(f"  warning: {w}")


def _download(client: Client, job: m.Job, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").write_text(json.dumps(client.get_result_json(job.id), indent=2) + "\n")
    for name in job.artifacts:
        client.download_artifact(job.id, name, out)
    print(f"wrote {out / 'result.json'} and {len(job.artifacts)} artifact(s) to {out}")


def _finish(client: Client, job: m.Job, args: argparse.Namespace) -> int:
    if job.state != "succeeded":
        print(_job_line(job), file=sys.stderr)
        return 1
    res = client.get_result(job.id)
    if getattr(args, "json", False):
        _print_json(client.get_result_json(job.id))
    else:
        _print_result(res)
    if getattr(args, "out", None):
        _download(client, job, Path(args.out))
    return 0


# ----------------------------------------------------------------------------------------------------------------------
# Commands
# ----------------------------------------------------------------------------------------------------------------------


def cmd_submit(client: Client, args: argparse.Namespace) -> int:
    rig = _load_json(args.rig) if args.rig else None
    if (rig is None) == (args.rig_id is None):
        raise SystemExit("calibbev-client submit: give --rig FILE or --rig-id ID")
    if args.frames:
        if rig is None:
            raise SystemExit("calibbev-client submit --frames needs --rig FILE")
        opts = {k: v for k, v in {"lidar_ids": args.lidar, "max_frames": args.max_frames,
                                  "refine": False if args.no_refine else None,
                                  "camera_stamps": args.camera_stamps}.items() if v is not None}
        job = client.create_job_from_frames(rig, args.frames, options=opts or None,
                                            idempotency_key=args.idempotency_key)
    else:
        upload_id = args.upload_id
        if args.log:
            up = client.upload(args.log, progress=not args.quiet, timeout=max(60.0, args.timeout))
            upload_id = up.id
            print(f"uploaded {args.log}: {up.id} ({up.size_bytes} bytes, sha256 {up.sha256})", file=sys.stderr)
        if upload_id is None:
            raise SystemExit("calibbev-client submit: give --log FILE, --upload-id ID or --frames DIR")
        job = client.create_job(upload_id=upload_id, rig=rig, rig_id=args.rig_id, rig_version=args.rig_version,
                                lidar_ids=args.lidar, max_frames=args.max_frames, start_ns=args.start_ns,
                                end_ns=args.end_ns, refine=False if args.no_refine else None,
                                camera_stamps=args.camera_stamps, idempotency_key=args.idempotency_key)
    print(f"job {job.id} {job.state}", file=sys.stderr)
    if not args.wait:
        print(job.id)
        return 0
    last: list[str] = []

    def show(j: m.Job) -> None:
        line = f"  {j.state} {j.stage} {j.progress:.0%}"
        if not args.quiet and (not last or last[-1] != line):
            print(line, file=sys.stderr)
            last.append(line)

    job = client.wait(job.id, timeout=args.timeout, on_update=show)
    return _finish(client, job, args)


def cmd_status(client: Client, args: argparse.Namespace) -> int:
    job = client.get_job(args.job_id)
    if args.json:
        _print_json(job)
    else:
        print(_job_line(job))
    return 0


def cmd_result(client: Client, args: argparse.Namespace) -> int:
    return _finish(client, client.get_job(args.job_id), args)


def cmd_wait(client: Client, args: argparse.Namespace) -> int:
    return _finish(client, client.wait(args.job_id, timeout=args.timeout), args)


def cmd_cancel(client: Client, args: argparse.Namespace) -> int:
    print(_job_line(client.cancel_job(args.job_id)))
    return 0


def cmd_jobs(client: Client, args: argparse.Namespace) -> int:
    page = client.list_jobs(state=args.state, rig_id=args.rig_id, limit=args.limit)
    for job in page.items:
        print(_job_line(job))
    return 0


def cmd_upload(client: Client, args: argparse.Namespace) -> int:
    up = client.upload(args.path, progress=True)
    if args.json:
        _print_json(up)
    else:
        print(up.id)
    return 0


def cmd_inspect(client: Client, args: argparse.Namespace) -> int:
    _print_json(client.inspect_upload(args.upload_id, rig_id=args.rig_id))
    return 0


def cmd_models(client: Client, args: argparse.Namespace) -> int:
    _print_json(client.models())
    return 0


def cmd_ready(client: Client, args: argparse.Namespace) -> int:
    r = client.wait_ready(timeout=args.wait) if args.wait else client.ready()
    _print_json(r)
    return 0


def cmd_rigs(client: Client, args: argparse.Namespace) -> int:
    a = args.rigs_action
    if a == "list":
        for r in client.iter_rigs():
            print(f"{r.id:<32} v{r.latest_version:<4} {r.name}")
    elif a == "get":
        rig = client.get_rig(args.rig_id, args.version)
        text = json.dumps(rig.rig, indent=2) + "\n"
        if args.out:
            Path(args.out).write_text(text)
        else:
            print(text, end="")
    elif a == "create":
        r = client.create_rig(_load_json(args.path), args.id)
        print(f"{r.rig_id} v{r.version}")
    elif a == "put":
        r = client.update_rig(args.rig_id, _load_json(args.path), args.expected_version)
        print(f"{r.rig_id} v{r.version}")
    elif a == "import":
        r = client.import_rig(Path(args.path).read_bytes(), args.format, rig_id=args.rig_id,
                              base_rig_id=args.base_rig_id, name=args.name)
        print(f"{r.rig_id} v{r.version}")
    elif a == "export":
        text = client.export_rig(args.rig_id, args.format, args.version)
        if args.out:
            Path(args.out).write_text(text)
        else:
            print(text, end="")
    elif a == "versions":
        for v in client.list_rig_versions(args.rig_id).items:
            print(f"v{v.version:<4} {v.created_at:%Y-%m-%d %H:%M:%S} {v.source:<18} {v.source_job_id or ''}")
    elif a == "delete":
        client.delete_rig(args.rig_id)
    elif a == "apply":
        r = client.apply_job(args.rig_id, args.job)
        print(f"{r.rig_id} v{r.version} (from job {args.job})")
    return 0


# ----------------------------------------------------------------------------------------------------------------------
# Parser
# ----------------------------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="calibbev-client", description="Client of the CalibBEV calibration service.")
    p.add_argument("--url", help="service URL (default $CALIBBEV_URL or http://127.0.0.1:8000)")
    p.add_argument("--api-key", help="API key (default $CALIBBEV_API_KEY)")
    p.add_argument("--http-timeout", type=float, default=60.0, help="seconds per HTTP request (default 60)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    s = sub.add_parser("submit", help="upload a log (or frames) and create a calibration job")
    s.add_argument("--rig", help="rig JSON file (sent inline)")
    s.add_argument("--rig-id", help="a rig of the registry instead of --rig")
    s.add_argument("--rig-version", type=int, help="version of --rig-id (default: latest)")
    s.add_argument("--log", help="MCAP log to upload")
    s.add_argument("--upload-id", help="an earlier upload instead of --log")
    s.add_argument("--frames", help="a folder of <sensor_id>__<frame_index>.<ext> files instead of a log")
    s.add_argument("--lidar", action="append", help="LiDAR id to calibrate (repeatable; default: all)")
    s.add_argument("--max-frames", type=int)
    s.add_argument("--start-ns", type=int)
    s.add_argument("--end-ns", type=int)
    s.add_argument("--no-refine", action="store_true", help="skip the fine stage")
    s.add_argument("--camera-stamps", choices=("auto", "checked", "trusted"),
                   help="trusted: the rig's cameras are hardware-triggered or stamped at exposure; checked: test the "
                        "stamps against the log (server default auto: what the rig's cameras declare)")
    s.add_argument("--idempotency-key", help="makes retrying the submission safe")
    s.add_argument("--wait", action="store_true", help="wait for the job and print the result")
    s.add_argument("--timeout", type=float, default=1800.0, help="seconds to wait (default 1800)")
    s.add_argument("--out", help="with --wait: write result.json and the overlays into this folder")
    s.add_argument("--json", action="store_true", help="print the result as JSON")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.set_defaults(run=cmd_submit)

    for name, fn, text in (("status", cmd_status, "a job's state"), ("result", cmd_result, "a job's result"),
                           ("wait", cmd_wait, "wait for a job"), ("cancel", cmd_cancel, "cancel a job")):
        c = sub.add_parser(name, help=text)
        c.add_argument("job_id")
        c.add_argument("--json", action="store_true")
        if name in ("result", "wait"):
            c.add_argument("--out", help="write result.json and the overlays into this folder")
        if name == "wait":
            c.add_argument("--timeout", type=float, default=1800.0)
        c.set_defaults(run=fn)

    j = sub.add_parser("jobs", help="list jobs")
    j.add_argument("--state")
    j.add_argument("--rig-id")
    j.add_argument("--limit", type=int, default=20)
    j.set_defaults(run=cmd_jobs)
    u = sub.add_parser("upload", help="upload an MCAP log")
    u.add_argument("path")
    u.add_argument("--json", action="store_true")
    u.set_defaults(run=cmd_upload)
    i = sub.add_parser("inspect", help="inventory and sync report of an upload")
    i.add_argument("upload_id")
    i.add_argument("--rig-id")
    i.set_defaults(run=cmd_inspect)
    sub.add_parser("models", help="the loaded model").set_defaults(run=cmd_models)
    r = sub.add_parser("ready", help="readiness (exit 2 when not ready)")
    r.add_argument("--wait", type=float, help="wait up to this many seconds for readiness")
    r.set_defaults(run=cmd_ready)

    rg = sub.add_parser("rigs", help="the rig registry")
    rs = rg.add_subparsers(dest="rigs_action", metavar="ACTION", required=True)
    rs.add_parser("list")
    g = rs.add_parser("get")
    g.add_argument("rig_id")
    g.add_argument("--version", type=int)
    g.add_argument("--out")
    c = rs.add_parser("create")
    c.add_argument("path")
    c.add_argument("--id")
    pt = rs.add_parser("put", help="store a new version")
    pt.add_argument("rig_id")
    pt.add_argument("path")
    pt.add_argument("--expected-version", type=int)
    im = rs.add_parser("import")
    im.add_argument("path")
    im.add_argument("--format", required=True)
    im.add_argument("--rig-id")
    im.add_argument("--base-rig-id")
    im.add_argument("--name")
    ex = rs.add_parser("export")
    ex.add_argument("rig_id")
    ex.add_argument("--format", default="calibbev")
    ex.add_argument("--version", type=int)
    ex.add_argument("--out")
    rs.add_parser("versions").add_argument("rig_id")
    rs.add_parser("delete").add_argument("rig_id")
    ap = rs.add_parser("apply", help="store a job's result as a new rig version")
    ap.add_argument("rig_id")
    ap.add_argument("--job", required=True)
    rg.set_defaults(run=cmd_rigs)
    return p


def main(argv: list[str] | None = None, *, client: Client | None = None) -> int:
    args = build_parser().parse_args(argv)
    own = client is None
    client = client or Client(args.url, args.api_key, timeout=args.http_timeout)
    try:
        return int(args.run(client, args) or 0)
    except JobTimeoutError as exc:
        print(f"calibbev-client: {exc.detail}", file=sys.stderr)
        return 3
    except CalibBEVClientError as exc:
        print(f"calibbev-client: {exc}", file=sys.stderr)
        for e in exc.errors[:10]:
            print(f"  {e.get('field', '')}: {e.get('message', '')}", file=sys.stderr)
        return 2
    finally:
        if own:
            client.close()


if __name__ == "__main__":
    sys.exit(main())
