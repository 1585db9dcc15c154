"""Run identity: what names a run, its dataset and its trained model, and what counts as done.

Every command derives these from here, so the same settings give the same name and hashes
whichever command computed them. Which fields enter which key comes from the config's field
metadata (`ablate.config.opt`: `stage`, `named`), not from lists kept here.

- dataset key: the fields whose stage is `collect` (plus the data format version);
- training hash: fusion, seed, model, sensors, the trainer fields that change results, the
  dataset key, the augmentation and the train-stage fields of data (standstill subsampling,
  extra datasets such as on-policy data);
- run name: `<fusion>-pe_<pos_enc>-se_<on|off>-<preset>[-<suite version>]-s<seed>` (the
  version is left out for v1, the benchmark the first runs were named under), with `-<hash>`
  appended when any other result-relevant field differs from the preset.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import time
from pathlib import Path

from ablate import config as C
from ablate.files import FileError, read_json, write_json_atomic

DATA_VERSION = 1
#: The revision of each benchmark version, raised when its routes, scenarios, traffic or expert
#: change what is recorded or scored (docs/benchmark.md, Suites). A nonzero revision enters the
#: dataset key and the evaluation key, so data and evaluations of an earlier revision are never
#: taken for current ones; run names keep the version alone.
SUITE_REVISIONS = {"v1": 0, "v2": 2}

#: The benchmark version of the runs made before the version was a setting: their names,
#: evaluation keys and configs read as v1.
LEGACY_SUITE_VERSION = C.LEGACY_SUITE_VERSION
#: The committed reference study: written only when asked for by name (sweep --reference or
#: --results-dir results); user runs go to the config's results_dir (runs/ by default).
REFERENCE_RESULTS = "results"
#: Committed output directories: changes there are results, not code.
OUTPUT_DIRS = (REFERENCE_RESULTS, "paper_tables")
#: Prose: its edits change no result, so they leave a revision clean.
PROSE = ("docs", "*.md")


def suite_revision(cfg) -> int:
    """The revision of cfg's benchmark version (SUITE_REVISIONS; 0 for an unlisted one)."""
    return SUITE_REVISIONS.get(cfg.world.suite_version, 0)


def short_hash(obj, n: int) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:n]


# ---------------------------------------------------------------------------------------------
# encodings: the one place 'default' becomes the fusion's own
# ---------------------------------------------------------------------------------------------
def resolve_encodings(cfg):
    """cfg with model.pos_enc / model.sensor_enc made concrete ('default' -> the fusion's own)."""
    from fusions.model import resolve_encodings as resolve
    from fusions.registry import get_fusion
    try:
        pos, sen = resolve(cfg.model, get_fusion(cfg.fusion))
    except ValueError as e:
        raise C.ConfigError(str(e)) from e
    model = dataclasses.replace(cfg.model, pos_enc=pos, sensor_enc=sen)
    return dataclasses.replace(cfg, model=model)


# ---------------------------------------------------------------------------------------------
# the dataset
# ---------------------------------------------------------------------------------------------
def _section(cfg, name: str, pred) -> dict:
    """The fields of section `name` whose metadata satisfies `pred`; a field with a `legacy`
    value only when it differs from it (so adding the field kept existing keys)."""
    legacy = C.legacy_values()
    keep = set(C.keys_where(pred, name))
    return {k: v for k, v in C.to_dict(getattr(cfg, name)).items()
            if k in keep and not (f"{name}.{k}" in legacy and v == legacy[f"{name}.{k}"])}


def dataset_spec(cfg) -> dict:
    """The config subset that determines the recorded data."""
    revision = suite_revision(cfg)
    return {"version": DATA_VERSION, **({"revision": revision} if revision else {}),
            "sensors": _section(cfg, "sensors", lambda m: True),
            "world": _section(cfg, "world", C.changes_dataset),
            "data": _section(cfg, "data", C.changes_dataset),
            "n_waypoints": int(cfg.model.n_waypoints),
            **({"path_points": int(cfg.model.path_points)} if cfg.model.path_points else {})}


def as_collected(cfg):
    """cfg as a dataset is driven: `world.hit_pedestrians` and `world.contacts`, evaluation
    settings the dataset key leaves out, at their defaults."""
    default = C.WorldConfig()
    world = dataclasses.replace(cfg.world, hit_pedestrians=default.hit_pedestrians, contacts=default.contacts)
    return dataclasses.replace(cfg, world=world)


def dataset_key(cfg) -> str:
    return short_hash(dataset_spec(cfg), 10)


def dataset_dir(cfg) -> Path:
    return Path(cfg.data.data_dir) / dataset_key(cfg)


# ---------------------------------------------------------------------------------------------
# the trained model
# ---------------------------------------------------------------------------------------------
def train_spec(cfg) -> dict:
    """What determines a trained model: fusion, seed, model, sensors, trainer, data. Takes the
    config as given; `train_hash` resolves the encodings first."""
    trainer = _section(cfg, "train", lambda m: m["stage"] == "train")
    augment = ("augment", "aug_yaw_deg", "aug_prob")
    sampling = {k: v for k, v in _section(cfg, "data", lambda m: m["stage"] == "train").items()
                if k not in augment}
    spec = {"fusion": cfg.fusion, "seed": int(cfg.seed), "model": _section(cfg, "model", lambda m: True),
            "sensors": _section(cfg, "sensors", lambda m: True), "train": trainer, "data": dataset_key(cfg),
            "augment": [getattr(cfg.data, k) for k in augment]}
    return {**spec, "sampling": sampling} if sampling else spec


def train_hash(cfg) -> str:
    """The training hash of cfg with its encodings resolved: the same from every command."""
    return short_hash(train_spec(resolve_encodings(cfg)), 12)


# ---------------------------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------------------------
def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _differing(cfg, keep, base=None) -> dict:
    """Fields of cfg for which `keep(metadata)` holds and whose value differs from `base` (by
    default: cfg's preset)."""
    keys = set(C.keys_where(keep))
    ref = _flat(C.to_dict(C.preset(cfg.preset) if base is None else base))
    cur = _flat(C.to_dict(cfg))
    return {k: v for k, v in sorted(cur.items()) if k in keys and ref.get(k) != v}


def differing_fields(cfg) -> dict:
    """Unnamed fields that change the trained model (collect or train stage) and differ from the
    preset: they name a run. Evaluation settings never do: they name an evaluation."""
    return _differing(cfg, lambda m: m["stage"] in ("collect", "train") and not m["named"])


def model_differences(a, b) -> dict:
    """{field: (value in a, value in b)} of the collect- and train-stage fields that differ."""
    a, b = resolve_encodings(a), resolve_encodings(b)
    was = _flat(C.to_dict(a))
    now = _differing(b, lambda m: m["stage"] in ("collect", "train"), base=a)
    return {k: (was.get(k), v) for k, v in now.items()}


def run_name(cfg) -> str:
    """Readable run name, e.g. `spatial-pe_sinusoidal-se_off-quick-v2-s0` (+ `-<hash>` if other
    result-relevant fields differ from the preset)."""
    r = resolve_encodings(cfg)
    version = "" if r.world.suite_version == LEGACY_SUITE_VERSION else f"-{r.world.suite_version}"
    name = f"{r.fusion}-pe_{r.model.pos_enc}-se_{C.ON_OFF[r.model.sensor_enc]}-{r.preset}{version}-s{r.seed}"
    diff = differing_fields(r)
    return name + ("-" + short_hash(diff, 6) if diff else "")


def run_dir(cfg) -> Path:
    return Path(cfg.results_dir) / run_name(cfg)


# ---------------------------------------------------------------------------------------------
# an evaluation of a trained model
# ---------------------------------------------------------------------------------------------
def evaluation_settings(cfg) -> dict:
    """What an evaluation measures besides the model: every evaluate-stage field (controller,
    suite sizes, evaluation seed, repeats, route seed) and the suite version."""
    keys = C.keys_where(lambda m: m["stage"] == "evaluate")
    flat = _flat(C.to_dict(cfg))
    revision = suite_revision(cfg)
    return {"world.suite_version": cfg.world.suite_version,
            **({"world.revision": revision} if revision else {}), **{k: flat[k] for k in keys}}


def run_config(run: Path):
    """The config a run was created with (its config.json, read as written then:
    `config.as_written_then`), or None for a new run."""
    p = Path(run) / "config.json"
    return C.load(p) if p.exists() else None


def evaluation_name(cfg, base) -> str | None:
    """None when cfg's evaluation settings are those of `base` (the run's own config): that
    evaluation lives in the run directory itself; else a readable directory name, e.g.
    `route_seed=7-1a2b3c`."""
    diff = _differing(cfg, lambda m: m["stage"] == "evaluate", base)
    if not diff:
        return None
    readable = "-".join(f"{k.rpartition('.')[2]}={_readable(v)}" for k, v in diff.items())
    return f"{readable[:60]}-{short_hash(diff, 6)}"


def _readable(value) -> str:
    """A setting as it reads in a directory name: lists joined by '+', path separators out."""
    text = "+".join(map(str, value)) if isinstance(value, list) else str(value)
    return text.replace("/", "_").replace(" ", "")


def evaluation_dir(run: Path, cfg) -> Path:
    """Where an evaluation of the model in `run` with cfg's settings is written: the run
    directory for the settings the run was made with, `<run>/eval/<name>/` for any other; so
    an evaluation with other settings never writes over the run's own, never renames the run
    and never retrains it."""
    name = evaluation_name(cfg, run_config(run) or cfg)
    return Path(run) if name is None else Path(run) / "eval" / name


def expert_root(cfg) -> Path:
    """`<results>/expert-<preset>/`: the expert's directory, as a run directory is a model's."""
    return Path(cfg.results_dir) / f"expert-{cfg.preset}"


def expert_dir(cfg, complete=None) -> Path:
    """Where `ablate evaluate --agent expert` writes an evaluation with cfg's settings:
    `expert_root` for the settings of its config.json (or, before there is one, those of
    `complete`, else cfg's own), `.../eval/<settings>/` for any other."""
    root = expert_root(cfg)
    name = evaluation_name(cfg, run_config(root) or complete or cfg)
    return root if name is None else root / "eval" / name


def evaluation_key(cfg, agent: str, suite: str) -> str:
    """The stage key of one suite's evaluation: the agent (checkpoint sha256 or "expert"), the
    suite and every evaluation setting. Settings at their field's default are left out of the
    hash, so adding a setting (with a default that changes nothing) keeps existing keys; the
    suite version counts as set unless it is v1, the default the first keys were made under."""
    defaults = {**_flat(C.to_dict(C.RunConfig())), "world.suite_version": LEGACY_SUITE_VERSION}
    settings = {k: v for k, v in evaluation_settings(cfg).items() if v != defaults.get(k)}
    return short_hash({"agent": agent, "suite": suite, **settings}, 12)


def is_finished(cfg, rd: Path | None = None) -> bool:
    """The run's model was trained under the config's training hash, and the evaluation with the
    config's settings (the run's own, or `eval/<settings>/` for others) holds every suite the
    config evaluates: a run driven on other routes is not finished for this config."""
    rd = Path(rd or run_dir(cfg))
    try:
        m = read_json(rd / "metrics.json", "run metrics")
        out = evaluation_dir(rd, cfg)
        e = m if out == rd else read_json(out / "metrics.json", "evaluation metrics")
    except (FileError, C.ConfigError):      # its config.json unreadable: the run says why when run
        return False
    return (m.get("train_hash") == train_hash(cfg)
            and all(s in (e.get("suites") or {}) for s in cfg.eval.suites))


def read_stages(run: Path) -> dict:
    """The stage markers of a run (stages.json): stage -> {"key", "s", "at"}. A marker only
    lets work be skipped, so an unreadable file means every stage is redone."""
    try:
        return (read_json(Path(run) / "stages.json", "stage markers")
                if (Path(run) / "stages.json").exists() else {})
    except FileError:
        return {}


def mark_stage(run: Path, stage: str, key: str, seconds: float) -> None:
    st = read_stages(run)
    st[stage] = {"key": key, "s": round(seconds, 2), "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    write_json_atomic(Path(run) / "stages.json", st)


CODE_DIRS = ("ablate", "fusions")


def code_hash() -> str:
    """A hash of the Python sources that compute results (ablate/, fusions/): unchanged by
    commits that touch only results or docs, changed by any edit to the code, committed or not."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for p in sorted(q for d in CODE_DIRS for q in (root / d).rglob("*.py")):
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:12]


def git_revision(root: Path | None = None) -> str:
    """The code revision of the checkout at `root` (this package's by default): HEAD, with
    `-dirty` when tracked code (not results or prose) has edits."""
    root = root or Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root, capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                *(f":(exclude){d}" for d in OUTPUT_DIRS + PROSE)], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (rev or "unknown") + ("-dirty" if dirty else "")
