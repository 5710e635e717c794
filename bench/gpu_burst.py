"""Helpers of the GPU burst (bench/gpu_train.sh) on a machine that reaches no package registry.

    python bench/gpu_burst.py wheels DIR          # the carried wheels this interpreter needs (paths, one a line)
    python bench/gpu_burst.py check --device cuda # every import of the run, all missing ones named; the device
    python bench/gpu_burst.py summary --run RUN --out OUT [--phase NAME=SECONDS ...]   # OUT/eval.json, burst.json
    python bench/gpu_burst.py trace               # the third-party modules a tiny train + evaluate + plot imports

``wheels`` and ``check`` use the standard library alone (``packaging`` when present), since they run before the
carried wheels are installed.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WHEEL_LIST = REPO / "bench" / "gpu_wheels.txt"
DEVICE_PACKAGES = REPO / "bench" / "gpu_device_packages.txt"

# Top-level third-party modules that the burst's train + evaluate + plot path imports, as `trace` finds them
# (tests/calibbev/test_gpu_burst.py keeps these in step with the trace). THIRD_PARTY are the ones the project and the
# plot import, and the carried wheels' modules; each is imported on its own by `check`, so that every missing one is
# named at once.
THIRD_PARTY = (
    "numpy", "torch", "numba", "llvmlite", "cv2", "yaml", "pydantic", "pydantic_core", "annotated_types",
    "typing_inspection", "typing_extensions", "matplotlib", "PIL", "scipy", "sympy", "mpmath",
)
# What those import in turn, as their versions need (python-dateutil 2.x imports six, 4.x does not; numpy.f2py tries
# charset_normalizer): `check` imports them only through the modules above, the test checks that the device has them.
TRANSITIVE = (
    "torchgen", "mpl_toolkits", "cycler", "dateutil", "fontTools", "kiwisolver", "packaging", "pyparsing", "six",
    "contourpy", "charset_normalizer",
)
# The project's modules the run goes through: the CLI commands, training, rendering, evaluation, export, the plot.
PROJECT = (
    "calibbev.commands", "calibbev.train", "calibbev.sim.shards", "calibbev.sim.simulate", "calibbev.evaluate",
    "calibbev.engine.inference", "calibbev.model.checkpoint", "matplotlib.pyplot",
)


def canonical(name: str) -> str:
    """PEP 503 normal form of a distribution name."""
    return re.sub(r"[-_.]+", "-", name).lower()


def read_pins(path: Path = WHEEL_LIST) -> dict[str, str]:
    """``{canonical name: version}`` of a NAME==VERSION list (``#`` comments)."""
    pins: dict[str, str] = {}
    for raw in path.read_text().splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        if not sep or not name.strip() or not version.strip():
            raise SystemExit(f"{path}: expected NAME==VERSION, got {raw!r}")
        pins[canonical(name.strip())] = version.strip()
    return pins


def read_names(path: Path = DEVICE_PACKAGES) -> set[str]:
    """Canonical distribution names of a one-a-line list (``#`` comments)."""
    return {canonical(s) for raw in path.read_text().splitlines() if (s := raw.split("#", 1)[0].strip())}


def _version_key(v: str):
    try:
        from packaging.version import Version

        return Version(v)
    except Exception:  # no packaging, or a version it rejects: compare the leading numbers
        return tuple(int(x) for x in re.findall(r"\d+", v.split("+")[0])[:4])


def _wheel_supported(filename: str) -> bool:
    """Whether this interpreter can install the wheel (its tags; a cpXY check without ``packaging``)."""
    try:
        from packaging.tags import sys_tags
        from packaging.utils import parse_wheel_filename

        ours = set(sys_tags())
        return any(t in ours for t in parse_wheel_filename(filename)[3])
    except ImportError:
        py = filename[:-4].split("-")[-3]
        return "py3" in py.split(".") or f"cp{sys.version_info.major}{sys.version_info.minor}" in py.split(".")


def wheels_to_install(folder: Path, pins: dict[str, str] | None = None) -> tuple[list[Path], list[str], list[str]]:
    """(wheels to install, notes, problems): a pinned wheel is installed unless this interpreter already holds its
    distribution at the pinned version or a newer one; a pin without a wheel in ``folder`` that this interpreter can
    install, where it is needed, is a problem."""
    from importlib.metadata import PackageNotFoundError, version

    pins = read_pins() if pins is None else pins
    files = sorted(folder.glob("*.whl")) if folder.is_dir() else []
    install, notes, problems = [], [], []
    for name, want in pins.items():
        try:
            have = version(name)
        except PackageNotFoundError:
            have = None
        if have is not None and _version_key(have) >= _version_key(want):
            notes.append(f"{name}: {have} already here (pinned {want}), not installed")
            continue
        prefix = f"{name.replace('-', '_')}-{want}-"
        match = [f for f in files if f.name.lower().startswith(prefix)]
        usable = [f for f in match if _wheel_supported(f.name)]
        if not usable:
            why = (f"{', '.join(f.name for f in match)} is not for this Python {platform.python_version()}"
                   if match else f"no {name}=={want} wheel in {folder}/")
            problems.append(f"{name}=={want} is needed ({'only ' + have if have else 'not installed'} here): {why}")
            continue
        install.append(usable[0])
        notes.append(f"{name}: installing {want}" + (f" over {have}" if have else ""))
    return install, notes, problems


def cmd_wheels(args: argparse.Namespace) -> int:
    install, notes, problems = wheels_to_install(Path(args.folder))
    for n in notes:
        print(f"wheels: {n}", file=sys.stderr)
    if problems:
        print("wheels: cannot install what the burst needs; fetch them where pip reaches a registry with "
              "bench/gpu_fetch_wheels.sh (3.12 for the device, 3.11 for this build machine) and carry the folder:",
              file=sys.stderr)
        for p in problems:
            print(f"  {p}", file=sys.stderr)
        return 1
    for f in install:
        print(f)
    return 0


def missing_imports(modules: tuple[str, ...] = THIRD_PARTY, project: tuple[str, ...] = PROJECT
                    ) -> tuple[dict[str, str], dict[str, str]]:
    """(``{module: error}`` of the third-party modules that do not import, ``{module: error}`` of the project's)."""
    bad: dict[str, str] = {}
    for m in modules:
        try:
            importlib.import_module(m)
        except Exception as exc:  # an ImportError, or a broken extension raising something else
            bad[m] = f"{type(exc).__name__}: {exc}"
    bad_project: dict[str, str] = {}
    if not bad:
        for m in project:
            try:
                importlib.import_module(m)
            except Exception as exc:
                bad_project[m] = f"{type(exc).__name__}: {exc}"
    return bad, bad_project


def cmd_check(args: argparse.Namespace) -> int:
    t0 = time.monotonic()
    bad, bad_project = missing_imports()
    if bad or bad_project:
        print("check: the burst cannot run here; missing or broken imports:", file=sys.stderr)
        for m, err in {**bad, **bad_project}.items():
            print(f"  {m}: {err}", file=sys.stderr)
        pins = read_pins()
        carried = [m for m in bad if canonical(m) in pins]
        if carried:
            print(f"  ({', '.join(carried)}: carried as wheels; give the wheel folder (WHEELS=..., carry it) and run "
                  "bench/gpu_fetch_wheels.sh where it is empty)", file=sys.stderr)
        return 1
    import numpy
    import torch

    line = (f"check: Python {platform.python_version()}, torch {torch.__version__}, numpy {numpy.__version__}, "
            f"{os.cpu_count()} CPUs; all {len(THIRD_PARTY) + len(PROJECT)} imports in {time.monotonic() - t0:.1f} s")
    print(line)
    if args.device.startswith("cuda"):
        if not torch.cuda.is_available():
            print(f"check: --device {args.device} but torch sees no CUDA device "
                  f"(torch {torch.__version__}, CUDA build {torch.version.cuda})", file=sys.stderr)
            return 1
        print(f"check: {torch.cuda.get_device_name(0)}, CUDA {torch.version.cuda}")
    return 0


def _read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def phase_durations(phases: dict[str, float]) -> dict[str, float]:
    """Each phase's own seconds, from the seconds since the start at which each ended (in the order they ran)."""
    out, last = {}, 0.0
    for name, end in phases.items():
        out[name] = round(end - last, 2)
        last = end
    return out


def summarise_run(run: Path, out: Path, phases: dict[str, float], extra: dict | None = None) -> dict:
    """Write ``out/eval.json`` (each ``run/eval-<protocol>.json``) and ``out/burst.json`` (phases, steps, the budget's
    cuts, the final estimate's errors per protocol); returns the burst record. ``phases`` maps each phase, in order,
    to the seconds since the burst's start at which it ended."""
    evals = {p.stem.removeprefix("eval-"): json.loads(p.read_text()) for p in sorted(run.glob("eval-*.json"))}
    out.mkdir(parents=True, exist_ok=True)
    if evals:
        (out / "eval.json").write_text(json.dumps(evals, indent=2) + "\n")
    recs = _read_jsonl(run / "metrics.jsonl")
    steps = {}
    for r in recs:
        if "loss/total" in r:
            steps[r["stage"]] = max(steps.get(r["stage"], 0), r["step"])
    cfg = json.loads((run / "config.json").read_text()) if (run / "config.json").is_file() else {}
    stage_s = {s: max(r["time_s"] for r in recs if r.get("stage") == s and "loss/total" in r) for s in steps}
    durations = phase_durations(phases)
    burst = {
        "host": platform.node(), "python": platform.python_version(), "cpus": os.cpu_count(),
        "phases_s": phases,  # seconds since the start at the end of each phase
        "phase_durations_s": durations,
        # the training command's seconds in its stages' steps (to the last logged step), and outside them: rendering
        # the frames, building the model, validations
        "stage_steps_s": stage_s,
        **({"train_outside_steps_s": round(durations["train"] - sum(stage_s.values()), 2)}
           if "train" in durations and stage_s else {}),
        "planned_steps": {s: cfg[s]["steps"] for s in ("implicit", "explicit") if s in cfg},
        "steps": steps,
        "time_budget_cuts": [r for r in recs if r.get("event") == "time_budget"],
        "seconds_per_step": {s: round(stage_s[s] / n, 4) for s, n in steps.items() if n},
        "eval_final": {p: {k: e.get(k) for k in ("n", "rre_mean", "rre_median", "rte_mean", "rte_median",
                                                 "accuracy")} for p, e in evals.items()},
        **(extra or {}),
    }
    try:
        import torch

        burst["torch"] = torch.__version__
        if torch.cuda.is_available():
            burst["gpu"] = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    (out / "burst.json").write_text(json.dumps(burst, indent=2) + "\n")
    return burst


def cmd_summary(args: argparse.Namespace) -> int:
    phases = {}
    for item in args.phase or []:
        k, _, v = item.partition("=")
        phases[k] = float(v)
    b = summarise_run(Path(args.run), Path(args.out), phases, {"status": args.status})
    print(f"summary: steps {b['steps']} of {b['planned_steps']}, "
          f"{len(b['time_budget_cuts'])} cut(s) by the time budget, evaluated: {sorted(b['eval_final']) or 'none'}")
    return 0




def trace_imports(work: Path) -> dict:
    """Run a tiny version of the burst in this process (train both stages, export, evaluate, plot) and return the
    top-level third-party modules it imported, with their distributions."""
    from importlib.metadata import packages_distributions

    from calibbev.cli import main
    from calibbev.train_config import TINY_MODEL_OVERRIDES

    run, cache = work / "run", work / "cache"
    sets = {**TINY_MODEL_OVERRIDES,  # small, so the trace runs every code path in seconds
            "batch_size": 2, "implicit.steps": 1, "explicit.steps": 1, "val_frames": 2,
            "synthetic.train_frames": 2, "synthetic.val_frames": 2, "synthetic.frames_per_scene": 2,
            "synthetic.workers": 1, "num_workers": 0, "synthetic.cache_dir": str(cache)}
    argv = ["train", "--preset", "lite", "--data", "synthetic", "--protocol", "mix", "--out", str(run),
            "--device", "cpu", "--no-progress", "--time-budget", "600"]
    for k, v in sets.items():
        argv += ["--set", f"{k}={json.dumps(v) if isinstance(v, list) else v}"]
    assert main(argv) == 0
    assert main(["model-export", str(run / "model.pt"), "--out", str(work / "model.pt")]) == 0
    assert main(["evaluate", "--checkpoint", str(work / "model.pt"), "--protocol", "drift", "--frames", "2",
                 "--device", "cpu", "--cache-dir", str(cache), "--out", str(run / "eval-drift.json")]) == 0
    import runpy

    argv0 = sys.argv
    sys.argv = ["plot_training.py", str(run / "metrics.jsonl"), "--out", str(work / "curve.png")]
    try:
        runpy.run_path(str(REPO / "bench" / "plot_training.py"), run_name="__main__")
    finally:
        sys.argv = argv0
    summarise_run(run, work / "out", {})
    stdlib = set(sys.stdlib_module_names)
    tops = sorted({m.split(".")[0] for m in list(sys.modules)} - stdlib)
    dists = packages_distributions()
    own = {"calibbev", "service", "bench", "tests", "__main__", "__mp_main__"}
    # a module that is no file or package (cython_runtime, which Cython's extensions register) comes from no
    # distribution and needs none
    mods = [m for m in tops if m not in own and not m.startswith("_")
            and (getattr(sys.modules.get(m), "__file__", None) or getattr(sys.modules.get(m), "__path__", None))]
    return {"modules": mods, "distributions": {m: sorted(set(dists.get(m, []))) for m in mods}}


def cmd_trace(args: argparse.Namespace) -> int:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        res = trace_imports(Path(tmp))
    print(json.dumps(res, indent=None if args.compact else 2))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("wheels", help="the carried wheels this interpreter needs")
    w.add_argument("folder")
    w.set_defaults(fn=cmd_wheels)
    c = sub.add_parser("check", help="every import of the run, and the device")
    c.add_argument("--device", default="cpu")
    c.set_defaults(fn=cmd_check)
    s = sub.add_parser("summary", help="OUT/eval.json and OUT/burst.json from a run folder")
    s.add_argument("--run", required=True)
    s.add_argument("--out", required=True)
    s.add_argument("--phase", action="append", metavar="NAME=SECONDS")
    s.add_argument("--status", default="done")
    s.set_defaults(fn=cmd_summary)
    t = sub.add_parser("trace", help="third-party modules of a tiny train + evaluate + plot, as JSON")
    t.add_argument("--compact", action="store_true")
    t.set_defaults(fn=cmd_trace)
    args = ap.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
