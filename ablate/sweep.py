"""`ablate sweep`: an ablation grid of runs on a local process pool or on Ray.

A grid is the product of ``--fusions``, ``--pos-enc``, ``--sensor-enc``, ``--seeds`` and any
number of ``--grid key=v1,v2`` axes over config fields, on top of the usual
``--preset/--config/--set`` base config. The unit of work is one run,
``ablate.pipeline.run(cfg) -> run_dir`` (injectable: ``sweep(..., runner=f)`` or the
module-level ``RUNNER``), which itself skips finished stages and resumes interrupted ones.

* The training dataset of each distinct data config is collected once, in the driver,
  before any run starts (``ablate.data.collect``), so parallel runs share it.
* A run whose evaluation with the config's settings (its own ``metrics.json``, or
  ``eval/<settings>/`` for other settings) holds every suite of ``cfg.eval.suites``, for a model
  trained under the config's training hash, is skipped. A run directory left by another config of
  the same name (e.g. after a preset revision) is not: ``ablate run`` retrains it, or, if it still
  holds that config's checkpoint, fails naming it, and the sweep records the failure.
  Any other existing run directory is re-run and resumes where it stopped.
* A failed run (exception, or a crashed worker process) writes ``error.txt`` (traceback)
  into its run directory and the sweep continues; a later successful run removes it.
* Local backend: up to ``--workers`` runs at once, each in its own spawned process (a crash
  cannot take the pool down), with ``--cpus-per-run`` torch/OpenMP threads.
  Ray backend (``pip install ray``): each run is a Ray task with ``num_cpus``/``num_gpus``;
  ``--address`` joins an existing cluster, otherwise a local instance is started.
* At the end a summary (run, status, minutes, DS per suite) is printed and optionally
  written (``--summary file.csv|.json``); the exit code is 1 if any run failed.
"""

from __future__ import annotations

import importlib
import itertools
import json
import multiprocessing as mp
import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from pathlib import Path

from ablate import config as C
from ablate.files import ensure_dir, write_json_atomic, write_text_atomic
from ablate.identity import (REFERENCE_RESULTS, dataset_key, evaluation_name, expert_dir, is_finished,
                             run_config, run_dir)
from fusions import registry

#: Default unit of work and dataset collector; tests and labs may replace them.
RUNNER = "ablate.pipeline:run"
COLLECTOR = "ablate.data:collect"
ERROR_FILE = "error.txt"


# --------------------------------------------------------------------------- naming
def _resolve(spec):
    """A callable from a callable or a "module:attr" string."""
    if callable(spec):
        return spec
    mod, _, attr = str(spec).partition(":")
    obj = importlib.import_module(mod)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def _spec_of(fn):
    """'module:qualname' for an importable top-level callable, else the object itself."""
    if isinstance(fn, str):
        return fn
    mod, qual = getattr(fn, "__module__", None), getattr(fn, "__qualname__", "")
    if mod and mod != "__main__" and "<" not in qual:
        try:
            if _resolve(f"{mod}:{qual}") is fn:
                return f"{mod}:{qual}"
        except Exception:  # noqa: BLE001
            pass
    return fn


# --------------------------------------------------------------------------- the grid
def parse_grid(items) -> dict:
    grid = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise C.ConfigError(f"--grid expects key=v1,v2,..., got '{item}'")
        grid[key.strip()] = C.parse_values(raw)
    return grid


def parse_seeds(text) -> list[int]:
    """'0,1,2' or '0-2' or '3' (a count is not assumed: '3' means seed 3)."""
    seeds = []
    for part in str(text).split(","):
        part = part.strip()
        if "-" in part[1:]:
            a, b = part.split("-", 1)
            seeds += list(range(int(a), int(b) + 1))
        elif part:
            seeds.append(int(part))
    return seeds



def expand(base, fusions=("spatial",), pos_encs=("default",), sensor_encs=("default",), seeds=(0,),
           grid: dict | None = None) -> list:
    """The RunConfigs of a grid (product of all axes), built strictly from ``base``."""
    base_tree = C.to_dict(base) if not isinstance(base, dict) else base
    axes = list((grid or {}).items())
    cfgs = []
    for fusion, pe, se, seed, *vals in itertools.product(fusions, pos_encs, sensor_encs, seeds,
                                                          *[v for _, v in axes]):
        over = {"fusion": fusion, "seed": int(seed), "model": {"pos_enc": pe, "sensor_enc": se}}
        for (key, _), v in zip(axes, vals):
            over = C.merge(over, C.nested(key, v))
        cfgs.append(C.from_dict(C.RunConfig, C.merge(base_tree, over)))
    return cfgs


#: The reference study's design (results/README.md, "Design"), chosen with `ablate power` on the
#: 25 x 36 study before it: every trained row with these training seeds and one evaluation of each
#: suite, on a longest6 of REFERENCE_SET's route count (its first 36 routes are longest6's own).
#: The route x method interaction, which seeds do not average, is what routes buy down.
REFERENCE_SEEDS = tuple(range(12))
#: The config fields the design sets under any --set of the command line.
REFERENCE_SET = {"world": {"longest6_routes": 108}}
#: The expert's reference rows: complete, and acting on one sensor (`eval.blind` names the one it
#: goes without); repeated, as they have no training seeds.
REFERENCE_EXPERTS = ("none", "camera", "lidar")
EXPERT_REPEATS = 3


def reference_rows(base, seed: int) -> list:
    """Every trained row of the study for one seed: the paper's fusions, ours without sensor
    encoding and without positional encoding, the single-sensor controls."""
    ours = registry.list_fusions("ours", table=True)
    return (expand(base, registry.paper_fusions(), seeds=(seed,))
            + expand(base, ours, sensor_encs=("off",), seeds=(seed,))
            + expand(base, ours, pos_encs=("none",), seeds=(seed,))
            + expand(base, registry.list_fusions("control"), seeds=(seed,)))


def reference_sweep(base, seeds=REFERENCE_SEEDS) -> list:
    """The reference study's runs, seed by seed: a study stopped part-way holds whole seeds of
    every row, so its rows always compare at the same seeds."""
    return [cfg for seed in seeds for cfg in reference_rows(base, seed)]


def reference_experts(base) -> list:
    """The configs of the expert's reference evaluations (`ablate evaluate --agent expert`), the
    complete expert first."""
    tree = C.to_dict(base)
    return [C.from_dict(C.RunConfig, C.merge(tree, {"eval": {"blind": b, "repeats": EXPERT_REPEATS}}))
            for b in REFERENCE_EXPERTS]


def evaluate_experts(cfgs, log, workers: int | None = None) -> list[dict]:
    """Evaluate each expert config (the first is the complete expert) on its suites into the
    directory `ablate evaluate --agent expert` uses (`identity.expert_dir`), skipping a suite
    already evaluated with the same settings; an interrupted suite resumes its finished routes.
    `workers` route processes (default: eval.workers). A failure is recorded (error.txt), not
    raised."""
    from ablate.evaluate import EXPERT, evaluate, evaluated
    rows = []
    for cfg in cfgs:
        out, t0 = expert_dir(cfg, cfgs[0]), time.time()
        try:
            if not (out / "config.json").exists():
                write_json_atomic(ensure_dir(out) / "config.json", C.to_dict(cfg))
            todo = [s for s in cfg.eval.suites if not evaluated(out, cfg, EXPERT, s)]
            for suite in todo:
                evaluate(cfg, EXPERT, suite, out, workers=workers, progress=False)
            status, err = ("done" if todo else "skipped"), ""
            (out / ERROR_FILE).unlink(missing_ok=True)
        except Exception as e:  # noqa: BLE001 - recorded, the others go on
            status, err = "failed", f"{type(e).__name__}: {e}".splitlines()[0][:300]
            _write_error(out, f"expert evaluation {out} failed\n{traceback.format_exc()}")
        name = str(out.relative_to(Path(cfg.results_dir)))
        log(f"sweep: {name} {status} ({(time.time() - t0) / 60:.1f} min){': ' + err if err else ''}")
        rows.append({"run": name, "run_dir": str(out), "status": status, "resumed": False,
                     "seconds": time.time() - t0, "error": err, "fusion": EXPERT, "seed": None,
                     "suites": _suite_ds(out)})
    return rows


# --------------------------------------------------------------------------- one run
def _write_error(rd: Path, text: str) -> None:
    ensure_dir(rd)
    write_text_atomic(rd / ERROR_FILE, text)


def _set_threads(threads: int) -> None:
    if threads and threads > 0:
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            os.environ[var] = str(threads)
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(threads)


def execute(runner, cfg_dict: dict, threads: int = 0) -> dict:
    """Run one config; never raises. Returns {"run", "run_dir", "status", "seconds", "error"}."""
    t0 = time.time()
    _set_threads(threads)
    cfg = C.from_dict(C.RunConfig, cfg_dict)
    rd = run_dir(cfg)
    try:
        out = _resolve(runner)(cfg)
        rd = Path(out) if out else rd
        (rd / ERROR_FILE).unlink(missing_ok=True)
        return {"run": rd.name, "run_dir": str(rd), "status": "done", "seconds": time.time() - t0,
                "error": ""}
    except KeyboardInterrupt:
        _write_error(rd, f"run {rd.name} interrupted after {time.time() - t0:.1f} s; "
                         "rerun the sweep to resume\n")
        raise
    except (Exception, SystemExit) as e:  # noqa: BLE001 - recorded, the sweep goes on
        tb = traceback.format_exc()
        _write_error(rd, f"run {rd.name} failed after {time.time() - t0:.1f} s\n{tb}")
        msg = f"{type(e).__name__}: {e}".splitlines()[0][:300]
        return {"run": rd.name, "run_dir": str(rd), "status": "failed", "seconds": time.time() - t0,
                "error": msg}


def _child(runner, cfg_dict, threads, conn) -> None:
    try:
        conn.send(execute(runner, cfg_dict, threads))
    finally:
        conn.close()


# --------------------------------------------------------------------------- backends
@dataclass
class Job:
    cfg: object
    run_dir: Path
    resumed: bool = False
    result: dict = field(default_factory=dict)


def _crashed(job: Job, why: str) -> dict:
    _write_error(job.run_dir, f"run {job.run_dir.name}: {why}\n")
    return {"run": job.run_dir.name, "run_dir": str(job.run_dir), "status": "failed", "seconds": 0.0,
            "error": why}


def _run_local(jobs, runner, workers, threads, report, start_method="spawn"):
    ctx = mp.get_context(start_method)
    pending = list(jobs)
    active = {}   # sentinel -> (process, conn, job, t0)
    while pending or active:
        while pending and len(active) < max(1, workers):
            job = pending.pop(0)
            recv, send = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_child, args=(runner, C.to_dict(job.cfg), threads, send),
                            name=f"sweep-{job.run_dir.name}", daemon=False)
            p.start()
            send.close()
            active[p.sentinel] = (p, recv, job, time.time())
        ready = wait(list(active))
        for s in ready:
            p, recv, job, t0 = active.pop(s)
            res = None
            try:
                if recv.poll():
                    res = recv.recv()
            except (EOFError, OSError):
                res = None
            p.join()
            recv.close()
            if res is None:
                res = _crashed(job, f"worker process died (exit code {p.exitcode})")
                res["seconds"] = time.time() - t0
            report(job, res)


def _run_inline(jobs, runner, threads, report):
    for job in jobs:
        report(job, execute(runner, C.to_dict(job.cfg), threads))


def _run_ray(jobs, runner, address, cpus_per_run, gpus_per_run, report):
    try:
        import ray
    except ImportError as e:
        raise C.ConfigError("the Ray backend needs Ray: pip install ray (or the 'ray' extra: "
                            "pip install -e '.[ray]')") from e
    if not ray.is_initialized():
        ray.init(address=address, ignore_reinit_error=True, include_dashboard=False)
    task = ray.remote(execute).options(num_cpus=cpus_per_run, num_gpus=gpus_per_run, max_retries=0)
    refs = {}
    for job in jobs:
        # Ray workers may run in another directory (or on another node with a shared filesystem):
        # give them absolute results / data paths (neither is part of a run's name or dataset key)
        d = C.to_dict(job.cfg)
        d["results_dir"] = str(Path(d["results_dir"]).resolve())
        d["data"]["data_dir"] = str(Path(d["data"]["data_dir"]).resolve())
        refs[task.remote(runner, d, int(cpus_per_run) if cpus_per_run >= 1 else 1)] = job
    while refs:
        done, _ = ray.wait(list(refs), num_returns=1)
        for ref in done:
            job = refs.pop(ref)
            try:
                res = ray.get(ref)
            except Exception as e:  # noqa: BLE001 - a crashed worker / lost node
                res = _crashed(job, f"Ray task failed: {type(e).__name__}: {str(e).splitlines()[0][:300]}")
            report(job, res)


# --------------------------------------------------------------------------- the sweep
def sweep(cfgs, *, backend="local", workers=1, runner=None, collector=None, collect=True, address=None,
          cpus_per_run=None, gpus_per_run=0, progress=True, log=None, start_method="spawn") -> list[dict]:
    """Run every config (skipping finished ones); returns one summary row per config:
    ``{"run", "run_dir", "status" (done | skipped | failed), "resumed", "seconds", "error",
    "fusion", "seed", "suites": {suite: DS}}``."""
    runner = _spec_of(runner if runner is not None else RUNNER)
    collector = collector if collector is not None else COLLECTOR
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    cpus = os.cpu_count() or 1
    if cpus_per_run is None:
        cpus_per_run = max(1, cpus // max(1, workers)) if backend == "local" else 1
    # dedupe (the same run requested twice is one run)
    jobs, seen = [], set()
    for cfg in cfgs:
        rd = run_dir(cfg)
        if rd in seen:
            continue
        seen.add(rd)
        jobs.append(Job(cfg, rd))
    rows: dict = {}
    todo = []
    for job in jobs:
        if is_finished(job.cfg, job.run_dir):
            rows[job.run_dir] = {"run": job.run_dir.name, "run_dir": str(job.run_dir), "status": "skipped",
                                 "seconds": 0.0, "error": ""}
        else:
            job.resumed = job.run_dir.exists()
            todo.append(job)
    log(f"sweep: {len(jobs)} runs, {len(jobs) - len(todo)} already finished, {len(todo)} to run "
        f"({backend}, {workers if backend == 'local' else 'ray'} workers)")
    # the dataset of each data config once, before any run
    if collect and todo:
        by_key: dict = {}
        for job in todo:
            by_key.setdefault(dataset_key(job.cfg), []).append(job)
        for key, group in list(by_key.items()):
            t0 = time.time()
            try:
                _resolve(collector)(group[0].cfg)
                log(f"sweep: dataset {key} ready ({time.time() - t0:.0f} s)")
            except Exception as e:  # noqa: BLE001
                why = f"dataset collection failed: {type(e).__name__}: {e}"
                log(f"sweep: {why}; {len(group)} run(s) depending on it are marked failed")
                tb = traceback.format_exc()
                for job in group:
                    _write_error(job.run_dir, f"{why}\n{tb}")
                    rows[job.run_dir] = {"run": job.run_dir.name, "run_dir": str(job.run_dir),
                                         "status": "failed", "seconds": 0.0, "error": why}
                todo = [j for j in todo if j not in group]
    n_done = [0]

    def report(job, res):
        n_done[0] += 1
        rows[job.run_dir] = res
        tail = f": {res['error']}" if res["status"] == "failed" else ""
        if progress:
            log(f"sweep: [{n_done[0]}/{len(todo)}] {res['run']} {res['status']} "
                f"({res['seconds'] / 60:.1f} min){tail}")

    if todo:
        if backend == "ray":
            # Ray ships the callable itself (cloudpickle); its workers need not import the caller
            _run_ray(todo, _resolve(runner), address, cpus_per_run, gpus_per_run, report)
        elif backend == "local":
            if workers <= 0:
                _run_inline(todo, runner, cpus_per_run, report)
            else:
                _run_local(todo, runner, workers, cpus_per_run, report, start_method)
        else:
            raise C.ConfigError(f"unknown backend '{backend}' (known: local, ray)")
    out = []
    for job in jobs:
        r = dict(rows[job.run_dir])
        r["resumed"] = job.resumed and r["status"] != "skipped"
        r["fusion"], r["seed"] = job.cfg.fusion, job.cfg.seed
        r["suites"] = _suite_ds(Path(r.get("run_dir") or job.run_dir))
        out.append(r)
    return out


def _suite_ds(rd: Path) -> dict:
    try:
        m = json.loads((rd / "metrics.json").read_text())
        return {s: v.get("DS") for s, v in (m.get("suites") or {}).items()}
    except (FileNotFoundError, json.JSONDecodeError, AttributeError):
        return {}


def format_summary(rows) -> str:
    suites = list(dict.fromkeys(s for r in rows for s in r["suites"]))
    head = ["run", "status", "min"] + [f"DS {s}" for s in suites]
    table = [head]
    for r in rows:
        status = r["status"] + (" (resumed)" if r.get("resumed") else "")
        table.append([r["run"], status, f"{r['seconds'] / 60:.1f}"]
                     + ["" if r["suites"].get(s) is None else f"{r['suites'][s]:.1f}" for s in suites])
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in table]
    counts = {k: sum(r["status"] == k for r in rows) for k in ("done", "skipped", "failed")}
    lines.append(f"{len(rows)} runs: {counts['done']} done, {counts['skipped']} skipped (finished before), "
                 f"{counts['failed']} failed"
                 + ("; see error.txt in their run directories" if counts["failed"] else ""))
    failed = [r for r in rows if r["status"] == "failed"]
    for r in failed:
        lines.append(f"  failed {r['run']}: {r['error']}")
    return "\n".join(lines)


def write_summary(rows, path) -> None:
    path = Path(path)
    ensure_dir(path.parent)
    if path.suffix == ".json":
        path.write_text(json.dumps(rows, indent=1, default=str))
        return
    import csv
    suites = list(dict.fromkeys(s for r in rows for s in r["suites"]))
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "fusion", "seed", "status", "resumed", "seconds", "error"]
                   + [f"DS_{s}" for s in suites])
        for r in rows:
            w.writerow([r["run"], r["fusion"], r["seed"], r["status"], r["resumed"], f"{r['seconds']:.1f}",
                        r["error"]]
                       + [r["suites"].get(s, "") for s in suites])


# --------------------------------------------------------------------------- CLI
def _csv(text):
    return [x.strip() for x in str(text).split(",") if x.strip()]


def add_arguments(parser) -> None:
    C.add_config_arguments(parser)
    paper = ",".join(registry.paper_fusions())
    parser.add_argument("--fusions", default=paper, help=f"comma-separated fusions (default: {paper})")
    parser.add_argument("--pos-enc", default="default",
                        help="comma-separated positional encodings: default,sinusoidal,learned,none")
    parser.add_argument("--sensor-enc", default="default",
                        help="comma-separated sensor encodings: default,on,off")
    parser.add_argument("--seeds", default=None,
                        help="seeds, e.g. 0,1,2 or 0-2 (default: 0; with --reference: the study's "
                             f"{REFERENCE_SEEDS[0]}-{REFERENCE_SEEDS[-1]}, or a part of them)")
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                        help="an extra grid axis over any config field, e.g. --grid train.lr=1e-3,3e-4 "
                             "(repeatable)")
    parser.add_argument("--reference", action="store_true",
                        help=f"the reference study: the paper's fusions, spatial w/o sensor enc. and w/o "
                             f"pos. enc., camera_only and lidar_only, each with seeds "
                             f"{REFERENCE_SEEDS[0]}-{REFERENCE_SEEDS[-1]} (run seed by seed) on a longest6 "
                             f"of {REFERENCE_SET['world']['longest6_routes']} routes, after the "
                             f"expert complete and blinded to each sensor ({EXPERT_REPEATS} repeats); "
                             "ignores the axes above except --seeds")
    parser.add_argument("--results-dir", default=None,
                        help="root of the run directories "
                             f"(default: runs; with --reference: {REFERENCE_RESULTS})")
    parser.add_argument("--backend", default="local", choices=("local", "ray"))
    parser.add_argument("--workers", type=int, default=1,
                        help="local backend: runs at once, each in its own process (0 = in this process)")
    parser.add_argument("--address", default=None,
                        help="Ray cluster address (default: start a local instance)")
    parser.add_argument("--cpus-per-run", type=float, default=None,
                        help="CPUs per run (torch threads locally; Ray num_cpus). "
                             "Default: cores / workers locally, 1 on Ray")
    parser.add_argument("--gpus-per-run", type=float, default=0,
                        help="Ray num_gpus per run (default 0)")
    parser.add_argument("--no-collect", action="store_true", help="do not pre-collect the shared datasets")
    parser.add_argument("--dry-run", action="store_true", help="list the runs and their state, run nothing")
    parser.add_argument("--summary", default=None, help="also write the summary to this .csv or .json file")


def base_config(args):
    """The sweep's base config. The reference study takes its design (REFERENCE_SET) under the
    command's --set and writes to REFERENCE_RESULTS unless --results-dir or --set results_dir=...
    says where."""
    given = C.parse_set(args.overrides)
    extra = C.merge(REFERENCE_SET, given) if args.reference else {}
    where = args.results_dir
    if where is None and args.reference and "results_dir" not in given:
        where = REFERENCE_RESULTS
    return C.from_args(args, **C.merge(extra, {"results_dir": where} if where else {}))


def reference_seeds(text) -> list[int]:
    """--seeds of the reference study: a part of REFERENCE_SEEDS (all of them by default)."""
    if text is None:
        return list(REFERENCE_SEEDS)
    seeds = parse_seeds(text)
    outside = sorted(set(seeds) - set(REFERENCE_SEEDS))
    if not seeds or outside:
        raise C.ConfigError(f"--seeds with --reference: a part of the study's seeds "
                            f"{REFERENCE_SEEDS[0]}-{REFERENCE_SEEDS[-1]}, got '{text}'")
    return seeds


def build_configs(args, base=None) -> list:
    base = base or base_config(args)
    if args.reference:
        return reference_sweep(base, reference_seeds(args.seeds))
    return expand(base, _csv(args.fusions), _csv(args.pos_enc), _csv(args.sensor_enc),
                  parse_seeds("0" if args.seeds is None else args.seeds), parse_grid(args.grid))


def refuse_another_design(cfgs) -> None:
    """The reference study writes whole runs of its own design: it never drives into runs of the
    same names evaluated with other settings (another study's, whose committed records have no
    checkpoints, so their models would be trained again over them)."""
    for cfg in cfgs:
        try:
            old = run_config(run_dir(cfg))
        except C.ConfigError as e:
            raise C.ConfigError(f"{run_dir(cfg)}: cannot tell which design its run is of ({e}); nothing "
                                "was written. Run this design with --results-dir DIR") from None
        other = None if old is None else evaluation_name(cfg, old)
        if other is not None:
            raise C.ConfigError(f"{run_dir(cfg)} holds a run of another design, evaluated with other "
                                f"settings than this one's ({other}); nothing was written. Run this "
                                "design with --results-dir DIR")


def main(args) -> int:
    base = base_config(args)
    cfgs = build_configs(args, base)
    if args.reference:
        refuse_another_design(cfgs)
    experts = reference_experts(base) if args.reference else []
    if args.dry_run:
        for cfg in cfgs:
            rd = run_dir(cfg)
            state = "finished" if is_finished(cfg, rd) else ("partial" if rd.exists() else "new")
            print(f"{state:8s} {rd}")
        from ablate.evaluate import EXPERT, evaluated
        for cfg in experts:
            out = expert_dir(cfg, experts[0])
            done = all(evaluated(out, cfg, EXPERT, s) for s in cfg.eval.suites)
            print(f"{'finished' if done else 'expert':8s} {out}")
        print(f"{len(cfgs)} runs" + (f" and {len(experts)} expert evaluations" if experts else ""),
              file=sys.stderr)
        return 0
    cpus = args.cpus_per_run
    if cpus is not None and args.backend == "local":
        cpus = int(cpus)
    # the expert rows first: they are cheap, and a study stopped part-way has its references
    rows = evaluate_experts(experts, lambda msg: print(msg, file=sys.stderr, flush=True), os.cpu_count())
    rows += sweep(cfgs, backend=args.backend, workers=args.workers, collect=not args.no_collect,
                  address=args.address, cpus_per_run=cpus, gpus_per_run=args.gpus_per_run)
    print(format_summary(rows))
    if args.summary:
        write_summary(rows, args.summary)
    return 1 if any(r["status"] == "failed" for r in rows) else 0
