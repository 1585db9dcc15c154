"""Run directories -> pandas frames, and the statistics the tables and plots report.

Two frames, used by `ablate.tables` and `ablate.plots`:

* **runs frame** — one row per (run, suite): ``run, method, fusion, pos_enc, sensor_enc, seed,
  suite, source, DS, RC, IS, Ped, Veh, Stat, Red, OR, Dev, TO, Block, km_driven, n_routes``.
* **routes frame** — one row per (run, suite, route): ``run, method, seed, suite, route_id,
  map_name, weather, daylight, length_m, completion, status, duration_s, DS, RC, IS``, the
  eight infraction *counts* (``OR`` = number of off-route episodes), ``off_route_m``,
  ``km_driven``, ``ending`` (``ablate.sim.scoring.route_ending``; NaN for CARLA files),
  ``lost_<loss>`` for each of ``ablate.sim.scoring.LOSSES`` (``ds_losses``: the DS points the
  route loses to that factor of its score; NaN for CARLA files), and per
  ability (``ablate.sim.scoring.ABILITIES``) ``n_<ability>`` (scenario instances attempted) and
  ``ok_<ability>`` (of them passed); NaN for records made before scenario outcomes were recorded.

``method`` identifies a configuration independent of its seed: the fusion name, plus
``,pos_enc=...`` / ``,sensor_enc=...`` when an encoding differs from the fusion's default, plus
``,key=value`` for every other config field that varies between the loaded runs (e.g. a
``--grid train.lr=...`` axis). ``method_label`` turns it into a readable row label and
``default_order`` sorts the rows, from the labels, roles and table order the fusions declare
(``fusions.registry``).

Sources: run directories (``results/<run>/{config.json, metrics.json, routes/<suite>.jsonl}``),
a summary CSV (``method,suite,seed,DS,RC,IS,Ped,Veh,Stat,Red,OR,Dev,TO,Block``) and CARLA
leaderboard 1.0 result JSON files. See ``docs/results.md``.

Statistics (percentile intervals with scipy.stats.bootstrap; docs/statistics.md):

* ``summarize`` — mean and sample std (ddof=1) over seeds of each suite-level metric.
* ``bootstrap_ci`` — a crossed ("two-way") bootstrap over routes *and* seeds: each resample
  draws seeds with replacement and, independently, routes with replacement, and recomputes
  the suite statistic (mean over the drawn seed x route cells for DS/RC/IS; total events /
  total km for the per-km rates). With one seed it is a bootstrap over routes.
* ``paired_compare`` — a method against a reference on the same routes, seed-aware
  (``ablate.stats.paired_test``): each method's training seeds are resampled independently
  and the routes jointly (paired), evaluation repeats inside; the p-value is a t-test on the
  variance components with Satterthwaite degrees of freedom.
* ``route_bootstrap_compare`` — the route-only paired bootstrap (each side averaged over its
  seeds first), which leaves training-seed variance out; kept as the baseline the seed-aware
  test is checked against.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from ablate import config as C
from ablate.files import read_json, sha256_file
from ablate.identity import LEGACY_SUITE_VERSION
from ablate.sim.scoring import (ABILITIES, KINDS, LOSSES, MIN_KM, SUCCESS, RouteRecord, aggregate,
                                ds_losses, off_route_m, route_ending, score_route)
from fusions import registry

SCORES = ("DS", "RC", "IS")
RATES = KINDS                       # Ped Veh Stat Red OR Dev TO Block
METRICS = SCORES + RATES
CSV_COLUMNS = ("method", "suite", "seed") + METRICS
HIGHER_IS_BETTER = {m: m in SCORES for m in METRICS}

#: Config fields that never make two runs different methods: those that change no result, and
#: the named ones a method id spells itself (fusion, encodings) or pools over (seed). Runs of
#: different presets stay different methods.
_IGNORED_FIELDS = frozenset(C.keys_where(lambda m: C.never_changes_results(m) or m["named"])) - {"preset"}


def fusion_defaults(fusion: str) -> tuple[str, bool]:
    """(pos_enc, sensor_enc) defaults of a registered fusion; ("none", False) for a fusion not
    registered here (a run of an uninstalled plugin), so its id names every encoding that is on."""
    if fusion not in registry.list_fusions():
        return "none", False
    d = registry.fusion_defaults(fusion)
    return d["pos_enc"], d["sensor_enc"]


def method_id(fusion: str, pos_enc=None, sensor_enc=None, extra: dict | None = None) -> str:
    """``fusion[,pos_enc=X][,sensor_enc=on|off][,key=value...]`` (non-default parts only)."""
    d_pe, d_se = fusion_defaults(fusion)
    parts = [fusion]
    if pos_enc not in (None, "", "default") and str(pos_enc) != d_pe:
        parts.append(f"pos_enc={pos_enc}")
    se = C.parse_on_off("sensor_enc", sensor_enc)
    if se is not None and se != d_se:
        parts.append(f"sensor_enc={'on' if se else 'off'}")
    for k, v in sorted((extra or {}).items()):
        parts.append(f"{k}={v}")
    return ",".join(parts)


def canonical_method(name: str) -> str:
    """Map a paper label ("TransFuser", "Ours") to its method id; other names unchanged."""
    return registry.fusion_by_label(name) or str(name).strip()


def _paper_label(fusion: str) -> str | None:
    return registry.fusion_label(fusion) if fusion in registry.list_fusions() else None


def split_evaluation(mid: str) -> tuple[str, str]:
    """("late", "[route_seed=7]") of the method id of a non-standard evaluation,
    "late [route_seed=7]"; (mid, "") for the standard one."""
    base, sep, rest = mid.partition(" [")
    return (base, "[" + rest) if sep and mid.endswith("]") else (mid, "")


def _setting_label(setting: str) -> str:
    """"blind=camera" -> "w/o camera" (eval.blind names the sensor the agent goes without),
    "expert_control=pid" -> "plan via PID", "repeats=1" -> "1 repeat"."""
    key, _, value = setting.partition("=")
    if key == "expert_control" and value == "pid":
        return "plan via PID"
    if key == "repeats":
        return f"{value} repeat" + ("" if value == "1" else "s")
    return f"w/o {value}" if key == "blind" else setting


def method_label(mid: str, labels: dict | None = None) -> str:
    """Readable row label: user labels first, then the fusions' paper labels, e.g.
    ``spatial,sensor_enc=off`` -> "Ours w/o sensor enc."; an evaluation with other settings
    keeps what differs: "Late Fusion [route_seed=7]", "Expert [w/o camera]"."""
    labels = labels or {}
    if mid in labels:
        return labels[mid]
    standard, evaluation = split_evaluation(mid)
    if evaluation:
        settings = ", ".join(map(_setting_label, evaluation[1:-1].split()))
        return f"{method_label(standard, labels)} [{settings}]"
    base, *parts = mid.split(",")
    if base == EXPERT and not parts:
        return labels.get(base, "Expert")
    paper = _paper_label(base)
    if paper is None and not parts:
        return mid
    text = labels.get(base, paper or base)
    extras = []
    for p in parts:
        k, _, v = p.partition("=")
        if k == "pos_enc":
            text += " w/o pos. enc." if v == "none" else f" w/ {v} pos. enc."
        elif k == "sensor_enc":
            text += " w/o sensor enc." if v == "off" else " w/ sensor enc."
        else:
            extras.append(p)
    if extras:
        text += " (" + ", ".join(extras) + ")"
    return text


def _row_key(mid: str, rows: list[str]) -> tuple:
    standard, evaluation = split_evaluation(mid)          # other evaluations follow their method
    base, *parts = standard.split(",")
    role = registry.fusion_role(base) if base in rows else None
    if role == "baseline" and not parts:                  # above the line, in table order
        return (0, rows.index(base), 0, standard, evaluation)
    group = {"ours": 0, "baseline": 1, "control": 2}.get(role, 3)
    pos = rows.index(base) if role in ("ours", "control") else 0
    return (1, group, pos, len(parts), standard, evaluation)


def default_order(methods) -> list[str]:
    """The baselines in table order, then each "ours" fusion with its ablations, the baselines'
    ablations, the controls and anything unregistered (roles and order from fusions.registry)."""
    rows = registry.list_fusions(table=True)
    return sorted(dict.fromkeys(methods), key=lambda m: _row_key(m, rows))


# --------------------------------------------------------------------------- validation
class ResultsError(ValueError):
    """Results that cannot be read, or runs that cannot be pooled, as they are. The message
    names the file (and the line, record or column) or the runs, and what is wrong."""


#: Ranges of the suite metrics; every per-km rate (and OR, a percentage) is >= 0.
SCORE_RANGES = {"DS": (0.0, 100.0), "RC": (0.0, 100.0), "IS": (0.0, 1.0)}


def metric_range(key: str) -> tuple[float, float]:
    return SCORE_RANGES.get(key, (0.0, math.inf))


def _range_text(lo: float, hi: float) -> str:
    return f">= {lo:g}" if math.isinf(hi) else f"in [{lo:g}, {hi:g}]"


def checked_number(where: str, key: str, value, lo: float = 0.0, hi: float = math.inf) -> float:
    """`value` as a float when it is a finite number in [lo, hi]; else ResultsError naming `where`.
    Text and booleans are not numbers here (a JSON "40" is a writer's bug, not a score)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ResultsError(f"{where}: {key} = {value!r} is not a finite number")
    if not lo <= value <= hi:
        raise out_of_range(where, key, value, lo, hi)
    return float(value)


def out_of_range(where: str, key: str, shown, lo: float, hi: float) -> ResultsError:
    return ResultsError(f"{where}: {key} = {shown!r} is out of range (must be {_range_text(lo, hi)})")


def checked_metric(where: str, key: str, value) -> float:
    return checked_number(where, key, value, *metric_range(key))


def _checked_count(where: str, key: str, value) -> int:
    v = checked_number(where, key, value)
    if not v.is_integer():
        raise ResultsError(f"{where}: {key} = {value!r} is not a whole number")
    return int(v)


def _read_object(path: Path, what: str) -> dict:
    data = read_json(path, what, error=ResultsError)
    if not isinstance(data, dict):
        raise ResultsError(f"{what} {path} holds a JSON {type(data).__name__}, not an object")
    return data


def _read_text(path: Path, what: str) -> str:
    try:
        return Path(path).read_text()
    except FileNotFoundError as e:
        raise ResultsError(f"{what} {path} does not exist") from e
    except (OSError, UnicodeDecodeError) as e:
        raise ResultsError(f"{what} {path} cannot be read: {e}") from e


# --------------------------------------------------------------------------- run directories
#: Where `ablate run` writes a run's evaluations with non-standard settings (<run>/eval/<key>/).
EVAL_DIR = "eval"


def is_evaluation_dir(d: Path) -> bool:
    """`<run>/eval/<key>/`: an evaluation with other settings than the run's standard one."""
    return d.parent.name == EVAL_DIR and (d.parent.parent / "metrics.json").is_file()


def find_run_dirs(paths) -> list[Path]:
    """Run directories (those holding metrics.json) at or one level below each path. A run's
    `eval/` evaluations are read only when a path names them (`<run>/eval/<key>` or
    `<run>/eval`); a directory given twice (under any spelling) is read once. A path that does
    not exist is a ValueError (a bad argument); an empty directory holds no runs."""
    out = {}
    for p in map(Path, [paths] if isinstance(paths, (str, Path)) else paths):
        if not p.exists():
            raise ValueError(f"no results in {p}: it does not exist")
        found = [p] if (p / "metrics.json").is_file() else sorted(q.parent for q in p.glob("*/metrics.json"))
        out.update((d.resolve(), d) for d in found)
    return list(out.values())


def _flatten(d: dict, prefix="") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = json.dumps(v) if isinstance(v, list) else v
    return out


_ROUTE_NUMBERS = {"length_m": (0.0, math.inf), "completion": (0.0, 1.0)}            # required
_ROUTE_OPTIONAL = {"duration_s": (0.0, math.inf), "off_route_m": (0.0, math.inf)}


def _check_route_dict(where: str, d, suite: str) -> None:
    if not isinstance(d, dict):
        raise ResultsError(f"{where}: a route record must be a JSON object, got {type(d).__name__}")
    missing = [k for k in ("suite", "route_id", *_ROUTE_NUMBERS) if k not in d]
    if missing:
        raise ResultsError(f"{where}: route record without {', '.join(missing)}")
    if d["suite"] != suite:
        raise ResultsError(f"{where}: a record of suite {d['suite']!r} in the routes file of {suite!r}")
    for k, (lo, hi) in _ROUTE_NUMBERS.items():
        checked_number(where, k, d[k], lo, hi)
    for k, (lo, hi) in _ROUTE_OPTIONAL.items():
        if k in d:
            checked_number(where, k, d[k], lo, hi)
    for j, ev in enumerate(d.get("events") or []):
        if isinstance(ev, dict) and "value" in ev:
            checked_number(f"{where}, event {j}", "value", ev["value"])


def _route_record(path: Path, n: int, line: str, suite: str) -> RouteRecord:
    where = f"routes file {path} line {n}"
    try:
        d = json.loads(line)
    except ValueError as e:
        raise ResultsError(f"{where} is not valid JSON (truncated or corrupted?): {e}; "
                           "evaluate the suite again to rewrite it") from e
    _check_route_dict(where, d, suite)
    where += f" (route {d['route_id']})"
    try:
        return RouteRecord.from_dict(d)
    except KeyError as e:
        raise ResultsError(f"{where}: an event or scenario without key {e}") from e
    except (TypeError, ValueError) as e:
        raise ResultsError(f"{where}: {e}") from e


def read_routes(run_dir: Path, suite: str) -> list[RouteRecord]:
    """The finished route records of `suite` in a run (or evaluation) directory, each checked;
    [] when it has no routes file for the suite. The `.<suite>.partial.jsonl` of a running
    evaluation is not read; a cut-off line in a finished file is corruption."""
    f = Path(run_dir) / "routes" / f"{suite}.jsonl"
    if not f.is_file():
        return []
    text = _read_text(f, "routes file")
    return [_route_record(f, n, line, suite) for n, line in enumerate(text.splitlines(), 1) if line.strip()]


def route_row(rec: RouteRecord) -> dict:
    s = score_route(rec)
    row = {"suite": rec.suite, "route_id": rec.route_id, "map_name": rec.map_name,
           "weather": rec.weather, "daylight": rec.daylight, "length_m": rec.length_m,
           "completion": rec.completion, "status": rec.status, "duration_s": rec.duration_s, **s}
    row.update({k: rec.count(k) for k in KINDS})
    row["off_route_m"] = off_route_m(rec)
    row["km_driven"] = rec.km_driven
    row["ending"] = route_ending(rec)
    row.update({f"lost_{k}": v for k, v in ds_losses(rec).items()})
    row.update(ability_counts(rec))
    return row


def ability_counts(rec: RouteRecord) -> dict:
    """{"n_<ability>": attempted instances, "ok_<ability>": passed ones} of a record (NaN when
    it records no scenario outcomes)."""
    out = {}
    for a in ABILITIES:
        got = None if rec.scenarios is None else \
            [sc for sc in rec.scenarios if sc.ability == a and sc.attempted]
        out[f"n_{a}"] = np.nan if got is None else len(got)
        out[f"ok_{a}"] = np.nan if got is None else sum(sc.outcome == SUCCESS for sc in got)
    return out


@dataclass
class Results:
    """The two frames of a set of sources, and the warnings met while reading them."""

    runs: pd.DataFrame
    routes: pd.DataFrame
    warnings: list = field(default_factory=list)

    def suites(self) -> list[str]:
        return list(dict.fromkeys(self.runs["suite"]))

    def methods(self, suite: str | None = None) -> list[str]:
        r = self.runs if suite is None else self.runs[self.runs["suite"] == suite]
        return default_order(r["method"])


RUN_COLUMNS = ["run", "method", "fusion", "pos_enc", "sensor_enc", "seed", "suite", "source",
               *METRICS, "km_driven", "n_routes"]
ROUTE_COLUMNS = ["run", "method", "seed", "suite", "route_id", "map_name", "weather", "daylight",
                 "length_m", "completion", "status", "duration_s", *SCORES, *KINDS, "off_route_m",
                 "km_driven", "ending", *(f"lost_{k}" for k in LOSSES),
                 *(f"{p}_{a}" for a in ABILITIES for p in ("n", "ok"))]


def _frame(rows, columns) -> pd.DataFrame:
    df = pd.DataFrame(rows)
    for c in columns:
        if c not in df:
            df[c] = np.nan
    return df[columns + [c for c in df.columns if c not in columns]]


def _varying_fields(flats) -> list[str]:
    """Config fields that vary between the loaded runs: they become part of the method id."""
    keys = set().union(*map(set, flats)) if flats else set()
    return sorted(k for k in keys - _IGNORED_FIELDS
                  if len({json.dumps(f.get(k), sort_keys=True) for f in flats}) > 1)


@dataclass
class RunDir:
    """One run directory, or one `<run>/eval/<key>/` evaluation of it, as read from disk."""

    dir: Path
    metrics: dict
    config: dict
    flat: dict
    evaluation: str = ""          # what differs from the standard evaluation ("" for the standard one)

    @property
    def name(self) -> str:
        return str(self.metrics.get("run") or self.dir.name)


def _standard_setting(key: str, value, flat_config: dict) -> bool:
    """An evaluation setting with the value of the run's own (standard) config, or unset there
    and null. Keys may be dotted ("eval.route_seed") or bare ("route_seed")."""
    if key in flat_config:
        same = [flat_config[key]]
    else:
        short = key.rpartition(".")[2]
        same = [v for k, v in flat_config.items() if k.rpartition(".")[2] == short]
    if not same:
        return value is None or value is False or value == "none"
    as_flat = json.dumps(value) if isinstance(value, list) else value          # as _flatten stores it
    return any(json.dumps(v, sort_keys=True) == json.dumps(as_flat, sort_keys=True) for v in same)


def _evaluation_settings(metrics: dict) -> dict:
    """The settings an evaluation's metrics.json describes: `evaluation` (or `eval_key`) when a
    dict, and the per-suite `evaluations` entries that `ablate evaluate` writes."""
    out = {}
    for k in ("evaluation", "eval_key"):
        if isinstance(metrics.get(k), dict):
            out.update(metrics[k])
    for entry in (metrics.get("evaluations") or {}).values():
        if isinstance(entry, dict):
            out.update({k: v for k, v in entry.items() if k != "key"})
    return out


def evaluation_label(metrics: dict, flat_config: dict, d: Path) -> str:
    """"route_seed=7" for an evaluation in <run>/eval/<key>/: the settings its metrics.json
    describes that differ from the run's config; the directory name when it says nothing more.
    A run made before `eval.seed` existed evaluated with its training seed."""
    standard = {**flat_config, "eval.seed": flat_config.get("eval.seed", flat_config.get("seed"))}
    unnamed = ("suite", "suites", "agent", "world.revision")
    parts = [f"{k.rpartition('.')[2]}={v}" for k, v in sorted(_evaluation_settings(metrics).items())
             if k not in unnamed and not _standard_setting(k, v, standard)]
    return " ".join(parts) or d.name


def read_run_dir(d: Path) -> RunDir:
    """metrics.json and config.json of a run directory (for an evaluation directory: its own
    metrics over the run's identity, and the run's config), each checked to be a JSON object."""
    if not is_evaluation_dir(d):
        config = _read_object(d / "config.json", "run config")
        metrics = _read_object(d / "metrics.json", "run metrics")
        return RunDir(d, metrics, config, _flatten(_with_defaults(config)))
    run = d.parent.parent
    identity = {k: v for k, v in _read_object(run / "metrics.json", "run metrics").items() if k != "suites"}
    metrics = {**identity, **_read_object(d / "metrics.json", "evaluation metrics")}
    config = _read_object(run / "config.json", "run config")
    flat = _flatten(_with_defaults(config))
    return RunDir(d, metrics, config, flat, evaluation_label(metrics, flat, d))


def _with_defaults(config: dict) -> dict:
    """A run's config with the fields added since it was written at their legacy value if they
    declare one (the value that reproduces the run), else at their default: a field that did
    not exist yet reads as a difference only where the run really was made otherwise. A config
    this version cannot read (a removed or plugin field) is compared as written."""
    try:
        return C.to_dict(C.from_dict(C.RunConfig, C.with_legacy_fields(config)))
    except C.ConfigError:
        return config


def _checked_suite_metrics(path: Path, suite: str, entry) -> dict:
    """A `suites` entry of metrics.json: every metric present, finite and in range."""
    where = f"run metrics {path}, suite {suite}"
    if not isinstance(entry, dict):
        raise ResultsError(f"{where}: expected an object of metrics, got {entry!r}")
    missing = [k for k in (*METRICS, "km_driven", "n_routes") if k not in entry]
    if missing:
        raise ResultsError(f"{where}: missing key(s) {', '.join(missing)}")
    n = _checked_count(where, "n_routes", entry["n_routes"])
    if n == 0:
        raise ResultsError(f"{where}: n_routes is 0, no route was evaluated")
    out = {k: checked_metric(where, k, entry[k]) for k in METRICS}
    out.update(km_driven=checked_number(where, "km_driven", entry["km_driven"]), n_routes=n)
    return out


def _suite_metrics(run: RunDir, suite: str, recs: list) -> dict:
    """The suite metrics of a run: from metrics.json (checked against its routes file), or
    aggregated from the routes file when metrics.json has no entry for the suite."""
    path, routes_file = run.dir / "metrics.json", run.dir / "routes" / f"{suite}.jsonl"
    entry = (run.metrics.get("suites") or {}).get(suite)
    if entry is None:
        if not recs:
            raise ResultsError(f"routes file {routes_file} holds no route records")
        return aggregate(recs)
    m = _checked_suite_metrics(path, suite, entry)
    if routes_file.is_file() and len(recs) != m["n_routes"]:
        raise ResultsError(f"run metrics {path} gives {m['n_routes']} routes of {suite}, its routes file "
                           f"{routes_file} holds {len(recs)} (one of them truncated or out of date?)")
    return m


#: The method id of the privileged expert's evaluations (`ablate evaluate --agent expert`).
EXPERT = "expert"


def is_expert(run: RunDir) -> bool:
    """An evaluation of the expert: its metrics.json says so (`agent`), or, written before it
    did, names no fusion in a directory `expert-*` (evaluate's default) or an evaluation of one."""
    m = run.metrics
    if m.get("agent") is not None:
        return m["agent"] == EXPERT
    base = run.dir.parent.parent if is_evaluation_dir(run.dir) else run.dir
    return not m.get("fusion") and base.name.startswith(EXPERT)


def _run_identity(run: RunDir) -> tuple[str, object, object, int]:
    """(fusion, pos_enc, sensor_enc, seed) of a run, checked; ("expert", None, None, seed) for
    an evaluation of the expert."""
    m, flat = run.metrics, run.flat
    where = f"run metrics {run.dir / 'metrics.json'}"
    if is_expert(run):
        return EXPERT, None, None, _checked_count(where, "seed", m.get("seed", run.config.get("seed", 0)))
    fusion = m.get("fusion") or run.config.get("fusion")
    if not isinstance(fusion, str) or not fusion:
        raise ResultsError(f"{where}: no fusion (neither metrics.json nor config.json names one)")
    seed = m.get("seed", run.config.get("seed"))
    if seed is None:
        raise ResultsError(f"{where}: no seed (neither metrics.json nor config.json gives one)")
    seed = _checked_count(where, "seed", seed)
    pos_enc = m.get("pos_enc", flat.get("model.pos_enc"))
    sensor_enc = m.get("sensor_enc", flat.get("model.sensor_enc"))
    return fusion, pos_enc, sensor_enc, seed


def run_method(run: RunDir, varying) -> str:
    fusion, pe, se, _ = _run_identity(run)
    mid = EXPERT if fusion == EXPERT else method_id(fusion, pe, se, {k: run.flat.get(k) for k in varying})
    return f"{mid} [{run.evaluation}]" if run.evaluation else mid


def _run_rows(run: RunDir, mid: str) -> tuple[list, list]:
    """(runs rows, routes rows) of one run directory: one runs row per suite it has results for."""
    d, (fusion, pe, se, seed) = run.dir, _run_identity(run)
    suites = run.metrics.get("suites") or {}
    if not isinstance(suites, dict):
        raise ResultsError(f"run metrics {d / 'metrics.json'}: `suites` is not an object")
    finished = [p.stem for p in sorted((d / "routes").glob("*.jsonl")) if not p.name.startswith(".")]
    runs, routes = [], []
    for suite in dict.fromkeys(list(suites) + finished):      # .<suite>.partial.jsonl: mid-evaluation
        recs = read_routes(d, suite)
        m = _suite_metrics(run, suite, recs)
        runs.append({"run": run.name, "method": mid, "fusion": fusion, "pos_enc": pe, "sensor_enc": se,
                     "seed": seed, "suite": suite, "source": str(d),
                     **{k: m.get(k, np.nan) for k in (*METRICS, "km_driven", "n_routes")}})
        routes += [{"run": run.name, "method": mid, "seed": seed, **route_row(r)} for r in recs]
    return runs, routes


# --------------------------------------------------------------------------- pooling checks
def refuse_duplicate_runs(runs: list[RunDir], mids: list[str]) -> None:
    """Two directories of one run (a copy, or a rerun of the same method and seed) would count
    as two seeds: refuse them, naming both. One name with two methods is two runs: a default
    that changed gives a new run the name an older one has."""
    seen: dict = {}
    for run, mid in zip(runs, mids):
        seed = _run_identity(run)[3]
        for key, what in ((("run", run.name, mid, run.evaluation), f"run {run.name}"),
                          (("seed", mid, seed), f"method {method_label(mid)}, seed {seed}")):
            if key in seen:
                same = seen[key].metrics.get("checkpoint_sha256") == run.metrics.get("checkpoint_sha256")
                why = "copies of one run (same checkpoint)" if same else "the same seed twice"
                raise ResultsError(f"{seen[key].dir} and {run.dir} are both {what}: {why} would count as "
                                   "two seeds; give each run once")
            seen[key] = run


def revision(run: RunDir) -> str:
    """The code a run was made with, as metrics.json records it."""
    m = run.metrics
    parts = [f"code_hash {m['code_hash']}"] if m.get("code_hash") else []
    return ", ".join(parts + [f"git_rev {m.get('git_rev') or 'unknown'}"])


def made_differently(a: RunDir, b: RunDir) -> bool:
    """Different code trees (code_hash when both runs have it, else git_rev, compared as
    written: "0974e22-dirty" is not "0974e22") or different datasets."""
    ma, mb = a.metrics, b.metrics
    if ma.get("code_hash") and mb.get("code_hash"):
        code = ma["code_hash"] != mb["code_hash"]
    else:
        code = str(ma.get("git_rev")) != str(mb.get("git_rev"))
    return code or bool(ma.get("dataset") and mb.get("dataset") and ma["dataset"] != mb["dataset"])


def mixed_runs(runs: list[RunDir], mids: list[str]) -> list[str]:
    """One message per method whose runs were made from different code or data."""
    by_method: dict = {}
    for run, mid in zip(runs, mids):
        by_method.setdefault(mid, []).append(run)
    out = []
    for mid, group in by_method.items():
        if any(made_differently(group[0], r) for r in group[1:]):
            listed = "; ".join(f"{r.dir} ({revision(r)}, dataset {r.metrics.get('dataset', 'unknown')})"
                               for r in group)
            out.append(f"runs of {method_label(mid)} made from different code or data: {listed}")
    return out


def suite_version(run: RunDir) -> str:
    """The benchmark version a run was driven on (v1 for runs made before it was a setting)."""
    return str((run.config.get("world") or {}).get("suite_version", LEGACY_SUITE_VERSION))


def refuse_mixed_versions(runs: list[RunDir]) -> None:
    """Scores of two benchmark versions are not comparable (other routes, rules and scenarios):
    one table never holds both, with or without --allow-mixed."""
    by_version: dict = {}
    for run in runs:
        by_version.setdefault(suite_version(run), run)
    if len(by_version) > 1:
        listed = "; ".join(f"{r.dir} (benchmark {v})" for v, r in sorted(by_version.items()))
        raise ResultsError(f"runs of different benchmark versions: {listed}; tabulate each version apart")


def suite_revisions(run: RunDir) -> dict:
    """{suite: the benchmark revision it was driven under} (0 where metrics.json names none:
    evaluations made before revisions were recorded)."""
    entries = run.metrics.get("evaluations") or {}
    return {suite: int((entries.get(suite) or {}).get("world.revision", 0))
            for suite in (run.metrics.get("suites") or {})}


def refuse_mixed_revisions(runs: list[RunDir]) -> None:
    """A revision changes what is scored (identity.SUITE_REVISIONS): one suite's scores of two
    revisions are not comparable, so a table never pools them, with or without --allow-mixed."""
    by_suite: dict = {}
    for run in runs:
        for suite, rev in suite_revisions(run).items():
            by_suite.setdefault(suite, {}).setdefault(rev, run)
    for suite, revs in sorted(by_suite.items()):
        if len(revs) > 1:
            listed = "; ".join(f"{r.dir} (revision {v})" for v, r in sorted(revs.items()))
            raise ResultsError(f"{suite} evaluations of different benchmark revisions: {listed}; "
                               "evaluate them again with the current code (ablate evaluate --run RUN)")


def load_runs(paths, allow_mixed: bool = False) -> Results:
    """Read run directories (or roots holding them) into the runs and routes frames. Refuses
    two directories of one run, runs of two benchmark versions or of one suite's two revisions,
    and runs of one method made from different code or data unless `allow_mixed` (then they are
    listed in `Results.warnings`)."""
    dirs = [read_run_dir(d) for d in find_run_dirs(paths)]
    refuse_mixed_versions(dirs)
    refuse_mixed_revisions(dirs)
    varying = _varying_fields([r.flat for r in dirs if not is_expert(r)])   # its config trains nothing
    mids = [run_method(r, varying) for r in dirs]
    refuse_duplicate_runs(dirs, mids)
    mixed = mixed_runs(dirs, mids)
    if mixed and not allow_mixed:
        raise ResultsError(f"{mixed[0]}; pool them anyway with --allow-mixed, or rerun them from one "
                           "revision")
    runs, routes = [], []
    for run, mid in zip(dirs, mids):
        r, rr = _run_rows(run, mid)
        runs += r
        routes += rr
    return Results(_frame(runs, RUN_COLUMNS), _frame(routes, ROUTE_COLUMNS), [f"pooled: {m}" for m in mixed])


# --------------------------------------------------------------------------- importers
def _csv_table(path: Path) -> tuple[list[str], list[tuple[int, dict]]]:
    """(header, [(line number, row)]) of a summary CSV; a row with another number of fields
    than the header (a cut-off last line) is refused."""
    text = _read_text(path, "summary CSV")
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader, [])]
        rows = []
        for row in reader:
            if not any(c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise ResultsError(f"summary CSV {path} line {reader.line_num}: {len(row)} fields, the "
                                   f"header has {len(header)} (truncated or corrupted?)")
            rows.append((reader.line_num, dict(zip(header, row))))
    except csv.Error as e:
        raise ResultsError(f"summary CSV {path} line {reader.line_num}: {e} (truncated or corrupted?)") from e
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise ResultsError(f"summary CSV {path}: missing CSV column(s) {', '.join(missing)} "
                           f"(expected {','.join(CSV_COLUMNS)})")
    return header, rows


def _csv_number(where: str, key: str, text: str, lo: float, hi: float) -> float:
    """An empty cell is a missing value; anything else must be a finite number in range."""
    if not text.strip():
        return np.nan
    try:
        value = float(text)
    except ValueError:
        raise ResultsError(f"{where}: {key} = {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ResultsError(f"{where}: {key} = {text!r} is not a finite number")
    if not lo <= value <= hi:
        raise out_of_range(where, key, text, lo, hi)
    return value


def _csv_record(path: Path, line: int, row: dict) -> dict:
    where = f"summary CSV {path} line {line}"
    for k in ("method", "suite"):
        if not row[k].strip():
            raise ResultsError(f"{where}: empty {k}")
    seed = _csv_number(where, "seed", row["seed"], 0.0, math.inf)
    if not (math.isnan(seed) or seed.is_integer()):
        raise ResultsError(f"{where}: seed = {row['seed']!r} is not a whole number")
    out = {**row, "method": canonical_method(row["method"]), "suite": row["suite"].strip(), "seed": seed}
    out.update({k: _csv_number(where, k, row[k], *metric_range(k)) for k in METRICS})
    return out


def _refuse_duplicate_rows(path: Path, records: list[tuple[int, dict]]) -> None:
    seen = {}
    for line, r in records:
        seed = "" if math.isnan(r["seed"]) else int(r["seed"])
        key = (r["method"], r["suite"], seed)
        if key in seen:
            shown = "(empty)" if seed == "" else seed
            raise ResultsError(f"summary CSV {path}: lines {seen[key]} and {line} are both method "
                               f"{r['method']}, suite {r['suite']}, seed {shown}: one row per method, suite "
                               "and seed")
        seen[key] = line


def load_csv(path) -> Results:
    """A summary CSV with the columns ``method,suite,seed,DS,RC,IS,Ped,...,Block``.

    ``seed`` may be empty (one row per method and suite, e.g. numbers from a paper); an empty
    metric cell is a missing value; every other cell must be a number in range (DS and RC in
    [0, 100], IS in [0, 1], rates >= 0). Extra columns are kept as text. Methods named like the
    paper's rows ("TransFuser", "Ours") map to their method ids so the default labels and the
    baseline/ours split apply."""
    path = Path(path)
    _, rows = _csv_table(path)
    records = [(line, _csv_record(path, line, row)) for line, row in rows]
    _refuse_duplicate_rows(path, records)
    df = _frame([r for _, r in records], list(CSV_COLUMNS))
    df["run"] = [f"{m}@{'' if pd.isna(s) else int(s)}" for m, s in zip(df["method"], df["seed"])]
    df["fusion"] = df["method"].str.split(",").str[0]
    df["source"] = str(path)
    return Results(_frame(df.to_dict("records"), RUN_COLUMNS), _frame([], ROUTE_COLUMNS))


CARLA_KEYS = {
    "collisions_pedestrian": "Ped", "collisions_vehicle": "Veh", "collisions_layout": "Stat",
    "red_light": "Red", "outside_route_lanes": "OR", "route_dev": "Dev", "route_timeout": "TO",
    "vehicle_blocked": "Block",
}
CARLA_SCORES = {"score_route": "RC", "score_penalty": "IS", "score_composed": "DS"}
_FLOAT = re.compile(r"\d+\.\d+|\d+")
#: How far score_composed may be from score_route x score_penalty (rounding by other writers).
DS_TOLERANCE = 0.01


def _off_route_metres(where: str, msg) -> float:
    """Metres off-route of one message: "...outside its route lanes for about 12.3 meters (..%...)",
    or a dict with `distance` / `meters` (some forks store dicts)."""
    if isinstance(msg, dict):
        key = next((k for k in ("distance", "meters") if k in msg), None)
        if key is None:
            raise ResultsError(f"{where}: off-route entry {msg!r} has no distance or meters")
        return checked_number(where, f"outside_route_lanes {key}", msg[key])
    m = _FLOAT.search(str(msg))
    if m is None:
        raise ResultsError(f"{where}: off-route message {msg!r} gives no distance (metres)")
    return float(m.group(0))


def _carla_section(where: str, r: dict, key: str) -> dict:
    sec = r.get(key)
    if not isinstance(sec, dict):
        raise ResultsError(f"{where}: missing key {key!r}" if sec is None else
                           f"{where}: {key} is not an object")
    return sec


def _carla_scores(where: str, sc: dict) -> dict:
    """RC, IS, DS of one record, in range and consistent (DS = RC x IS, as the leaderboard scores)."""
    missing = [k for k in CARLA_SCORES if k not in sc]
    if missing:
        raise ResultsError(f"{where}: missing key(s) {', '.join('scores.' + k for k in missing)}")
    out = {col: checked_number(where, f"scores.{k}", sc[k], *metric_range(col))
           for k, col in CARLA_SCORES.items()}
    if abs(out["DS"] - out["RC"] * out["IS"]) > DS_TOLERANCE:
        raise ResultsError(f"{where}: scores.score_composed = {out['DS']:g} is not score_route x "
                           f"score_penalty = {out['RC'] * out['IS']:g}")
    return out


def _carla_infractions(where: str, inf: dict) -> tuple[dict, float]:
    """(counts by our kind, metres off-route) of one record's infraction lists."""
    missing = [k for k in CARLA_KEYS if k not in inf]
    if missing:
        raise ResultsError(f"{where}: missing key(s) {', '.join('infractions.' + k for k in missing)}")
    bad = [k for k in CARLA_KEYS if not isinstance(inf[k], list)]
    if bad:
        raise ResultsError(f"{where}: infractions.{bad[0]} is not a list")
    counts = {k: len(inf[ck]) for ck, k in CARLA_KEYS.items()}
    return counts, sum(_off_route_metres(where, m) for m in inf["outside_route_lanes"])


def _carla_route(path: Path, r, i: int) -> dict:
    """One leaderboard record -> the route columns (see load_carla_json), every key checked."""
    rid = r.get("route_id", i) if isinstance(r, dict) else i
    where = f"CARLA result file {path}, record {i} (route {rid})"
    if not isinstance(r, dict):
        raise ResultsError(f"{where}: not an object")
    sc = _carla_scores(where, _carla_section(where, r, "scores"))
    meta = _carla_section(where, r, "meta")
    if "route_length" not in meta:
        raise ResultsError(f"{where}: missing key 'meta.route_length'")
    length = checked_number(where, "meta.route_length", meta["route_length"])
    counts, off_m = _carla_infractions(where, _carla_section(where, r, "infractions"))
    duration = meta.get("duration_game") or 0.0
    row = {"route_id": rid, "map_name": meta.get("town", ""), "weather": meta.get("weather", ""),
           "daylight": meta.get("daylight", ""), "length_m": length, "completion": sc["RC"] / 100.0,
           "status": r.get("status", ""), "duration_s": checked_number(where, "meta.duration_game", duration),
           **sc, **counts, "off_route_m": off_m}
    row["km_driven"] = sc["RC"] / 100.0 * length / 1000.0
    return row


def _carla_records(path: Path) -> list:
    data = _read_object(path, "CARLA result file")
    checkpoint = data.get("_checkpoint")
    records = checkpoint.get("records") if isinstance(checkpoint, dict) else None
    if records is None:
        raise ResultsError(f"{path}: not a CARLA leaderboard result file (no _checkpoint.records)")
    if not isinstance(records, list):
        raise ResultsError(f"CARLA result file {path}: _checkpoint.records is not a list")
    if not records:
        raise ResultsError(f"CARLA result file {path}: _checkpoint.records is empty, no route was evaluated")
    return records


def load_carla_json(path, method: str | None = None, suite: str = "longest6", seed=None) -> Results:
    """One CARLA leaderboard 1.0 result file (``_checkpoint.records``) as one run.

    Per route: RC = ``score_route``, IS = ``score_penalty``, DS = ``score_composed`` (as the
    leaderboard scored them, stop-sign penalties included); infraction counts are the lengths
    of the ``infractions`` lists; km driven = score_route/100 x ``meta.route_length``; the
    off-route metres are parsed from the ``outside_route_lanes`` message. Suite per-km rates
    are then total / total km driven (TransFuser's corrected parser), not the leaderboard's
    own ``global_record`` (which sums per-route rates). A record without any of these keys, or
    with a value out of range, is refused (ResultsError naming the file and the record)."""
    path = Path(path)
    records = _carla_records(path)
    method = canonical_method(method or path.stem)
    run = f"{method}@{path.stem}" if seed is None else f"{method}@{seed}"
    ids = {"run": run, "method": method, "seed": seed, "suite": suite}
    rows = [{**ids, **_carla_route(path, r, i)} for i, r in enumerate(records)]
    routes = _frame(rows, ROUTE_COLUMNS)
    agg = summarize_routes(routes)
    agg.update({"run": run, "method": method, "fusion": method.split(",")[0], "seed": seed,
                "suite": suite, "source": str(path)})
    return Results(_frame([agg], RUN_COLUMNS), routes)


def summarize_routes(routes: pd.DataFrame) -> dict:
    """Suite metrics of a set of route rows: DS/RC/IS means, per-km rates (OR as % of km)."""
    km = float(routes["km_driven"].sum())
    denom = max(km, MIN_KM)
    out = {k: float(routes[k].mean()) for k in SCORES}
    for k in RATES:
        out[k] = (100.0 * routes["off_route_m"].sum() / 1000.0 / denom) if k == "OR" \
            else float(routes[k].sum()) / denom
    out["km_driven"] = km
    out["n_routes"] = len(routes)
    return out


def parse_source(src, suite: str | None = None) -> tuple[str | None, Path, str]:
    """(method or None, path, suite) of a source: ``path``, ``METHOD=path.json`` or
    ``METHOD=path.json@SUITE`` (the suite of a CARLA file defaults to longest6)."""
    src, method = str(src), None
    if "=" in src and not Path(src).exists():
        method, src = src.split("=", 1)
    csuite = suite or "longest6"
    if "@" in src and not Path(src).exists():
        src, csuite = src.rsplit("@", 1)
    return method, Path(src), csuite


class _FileSources:
    """CSV and CARLA sources read so far: refuses a file given twice, a copy of a CARLA file
    given as another seed of its method, and one (method, suite, seed) in two CSV files."""

    def __init__(self):
        self.paths: dict = {}
        self.carla: dict = {}
        self.csv_rows: dict = {}

    def once(self, p: Path) -> None:
        key = p.resolve()
        if key in self.paths:
            raise ResultsError(f"{p} is given twice (also as {self.paths[key]}): its results would "
                               "count twice")
        self.paths[key] = p

    def carla_seed(self, p: Path, method: str, suite: str) -> int:
        key = (method, suite, sha256_file(p))
        if key in self.carla:
            raise ResultsError(f"{self.carla[key]} and {p} are the same CARLA result file: as two seeds of "
                               f"{method_label(method)} they would count one evaluation twice")
        self.carla[key] = p
        return sum(k[:2] == (method, suite) for k in self.carla) - 1

    def csv_seeds(self, p: Path, runs: pd.DataFrame) -> None:
        for m, s, seed in zip(runs["method"], runs["suite"], runs["seed"]):
            if pd.isna(seed):
                continue
            key = (m, s, int(seed))
            if key in self.csv_rows and self.csv_rows[key] != p:
                raise ResultsError(f"{self.csv_rows[key]} and {p} both hold method {m}, suite {s}, "
                                   f"seed {int(seed)}")
            self.csv_rows[key] = p


def _read_file_source(src, suite, seen: _FileSources):
    """Results of a CSV or CARLA source, or None for a run directory / results root."""
    method, p, csuite = parse_source(src, suite)
    if p.suffix.lower() == ".csv":
        seen.once(p)
        res = load_csv(p)
        seen.csv_seeds(p, res.runs)
        return res
    if p.suffix.lower() == ".json" and p.name != "metrics.json":
        seen.once(p)
        m = canonical_method(method or p.stem)
        return load_carla_json(p, method=m, suite=csuite, seed=seen.carla_seed(p, m, csuite))
    return None


def load_sources(sources, suite: str | None = None, allow_mixed: bool = False) -> Results:
    """Any mix of run directories / results roots, ``*.csv`` summaries and CARLA ``*.json``.

    A CARLA file may be given as ``METHOD=path.json`` or ``METHOD=path.json@SUITE``; several
    files of one method are its seeds, numbered in order. See `load_runs` for `allow_mixed`."""
    runs, routes, dirs, seen = [], [], [], _FileSources()
    for src in sources:
        res = _read_file_source(src, suite, seen)
        if res is None:
            p = parse_source(src, suite)[1]
            dirs.append(p if p.name != "metrics.json" else p.parent)
            continue
        runs.append(res.runs)
        routes.append(res.routes)
    warnings = []
    if dirs:
        res = load_runs(dirs, allow_mixed=allow_mixed)
        runs.append(res.runs)
        routes.append(res.routes)
        warnings = res.warnings
    if not runs:
        return Results(_frame([], RUN_COLUMNS), _frame([], ROUTE_COLUMNS))
    runs_df = pd.concat([r for r in runs if len(r)] or runs[:1], ignore_index=True)
    routes_df = pd.concat([r for r in routes if len(r)] or routes[:1], ignore_index=True)
    return Results(runs_df, routes_df, warnings)


# --------------------------------------------------------------------------- statistics
def summarize(runs: pd.DataFrame, suite: str | None = None, metrics=METRICS) -> pd.DataFrame:
    """Mean, sample std (ddof=1; NaN for one seed) and seed count per (suite, method, metric).

    Long format: columns ``suite, method, metric, mean, std, n``."""
    df = runs if suite is None else runs[runs["suite"] == suite]
    rows = []
    for (s, m), g in df.groupby(["suite", "method"], sort=False):
        for k in metrics:
            v = pd.to_numeric(g[k], errors="coerce").dropna().to_numpy(float)
            rows.append({"suite": s, "method": m, "metric": k,
                         "mean": float(v.mean()) if len(v) else np.nan,
                         "std": float(v.std(ddof=1)) if len(v) > 1 else np.nan, "n": len(v)})
    return pd.DataFrame(rows, columns=["suite", "method", "metric", "mean", "std", "n"])


def _cells(routes: pd.DataFrame, suite: str, method: str, metric: str):
    """(numerator, denominator) matrices seeds x routes; denominator None for score means.

    Routes not evaluated by every seed are dropped."""
    g = routes[(routes["suite"] == suite) & (routes["method"] == method)].copy()
    if g.empty:
        raise ValueError(f"no per-route records for method {method!r} on suite {suite!r}")
    g["_seed"] = g["seed"].astype(str)
    g["_route"] = g["route_id"].astype(str)
    if metric in SCORES:
        num_col, den_col, scale = metric, None, 1.0
    elif metric == "OR":
        num_col, den_col, scale = "off_route_m", "km_driven", 0.1     # 100 x m / 1000
    else:
        num_col, den_col, scale = metric, "km_driven", 1.0
    num = g.pivot_table(index="_seed", columns="_route", values=num_col, aggfunc="mean")
    num = num.dropna(axis=1)
    N = num.to_numpy(float) * scale
    D = None
    if den_col:
        D = g.pivot_table(index="_seed", columns="_route", values=den_col, aggfunc="mean")[num.columns]
        D = D.to_numpy(float)
    return N, D, list(num.columns)


def _stat_from_cells(N, D):
    """A vectorised statistic of index samples over the cell matrices."""

    def stat(*idx, axis=-1):
        if len(idx) == 1:
            r = np.asarray(idx[0])
            n = N[:, r]                      # (S, ..., R)
            n = np.moveaxis(n, 0, -2)        # (..., S, R)
            if D is None:
                return n.mean(axis=(-1, -2))
            d = np.moveaxis(D[:, r], 0, -2)
            return n.sum(axis=(-1, -2)) / np.maximum(d.sum(axis=(-1, -2)), MIN_KM)
        r, s = np.asarray(idx[0]), np.asarray(idx[1])
        n = N[s[..., :, None], r[..., None, :]]     # (..., S, R)
        if D is None:
            return n.mean(axis=(-1, -2))
        d = D[s[..., :, None], r[..., None, :]]
        return n.sum(axis=(-1, -2)) / np.maximum(d.sum(axis=(-1, -2)), MIN_KM)

    return stat


def point_estimate(N, D) -> float:
    return float(N.mean()) if D is None else float(N.sum() / max(D.sum(), MIN_KM))


def bootstrap_ci(routes: pd.DataFrame, suite: str, method: str, metric: str, *, confidence=0.95,
                 n_resamples=2000, seed=0, over=("routes", "seeds")) -> tuple[float, float, float]:
    """(estimate, low, high): percentile bootstrap CI of a suite metric of one method, over
    routes and seeds (crossed resampling; see the module docstring). ``over=("routes",)``
    keeps the seeds fixed."""
    N, D, _ = _cells(routes, suite, method, metric)
    est = point_estimate(N, D)
    n_seeds, n_routes = N.shape
    use_seeds = "seeds" in over and n_seeds > 1
    if n_routes < 2:
        if not use_seeds:
            return est, np.nan, np.nan
        N, D = N.T, None if D is None else D.T     # one route: resample seeds only
        n_seeds, n_routes, use_seeds = 1, N.shape[1], False
    samples = [np.arange(n_routes)] + ([np.arange(n_seeds)] if use_seeds else [])
    res = stats.bootstrap(tuple(samples), _stat_from_cells(N, D), n_resamples=n_resamples,
                          vectorized=True, paired=False, confidence_level=confidence,
                          method="percentile", rng=np.random.default_rng(seed))
    return est, float(res.confidence_interval.low), float(res.confidence_interval.high)


def seed_ci(values, *, confidence=0.95, n_resamples=2000, seed=0) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean over seeds (for sources without per-route data)."""
    v = np.asarray(pd.to_numeric(pd.Series(values), errors="coerce").dropna(), float)
    if len(v) < 2:
        return np.nan, np.nan
    res = stats.bootstrap((v,), np.mean, n_resamples=n_resamples, confidence_level=confidence,
                          method="percentile", rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def _route_sums(routes, suite, method, metric):
    """Per route, averaged over the method's seeds: (numerator, denominator or None) Series."""
    N, D, cols = _cells(routes, suite, method, metric)
    num = pd.Series(N.mean(axis=0), index=cols)
    den = None if D is None else pd.Series(D.mean(axis=0), index=cols)
    return num, den


def paired_compare(routes: pd.DataFrame, suite: str, method: str, reference: str, metric: str = "DS", *,
                   confidence=0.95, n_resamples=4000, seed=0) -> dict:
    """The seed-aware paired test of ``metric(method) - metric(reference)`` (ablate.stats,
    docs/statistics.md): training seeds, routes and evaluation repeats all enter its variance.
    Returns the keys of `route_bootstrap_compare` plus the seed and repeat counts and a
    ``message`` when a side has one seed (its seed variance is not estimated)."""
    from ablate import stats as ST
    return ST.paired_test(routes, suite, method, reference, metric, confidence=confidence,
                          n_resamples=n_resamples, seed=seed).as_dict()


def route_bootstrap_compare(routes: pd.DataFrame, suite: str, method: str, reference: str, metric: str = "DS",
                            *, confidence=0.95, n_resamples=4000, seed=0) -> dict:
    """Paired bootstrap over routes only of ``metric(method) - metric(reference)``, each side
    averaged over its seeds first. It leaves out training-seed variance, so it overstates
    significance when seeds differ (tests/test_stats.py shows it); kept as the reference the
    seed-aware test is checked against.

    Returns ``{"metric", "method", "reference", "estimate", "reference_value", "diff",
    "ci_low", "ci_high", "p_value", "n_routes"}``."""
    na, da = _route_sums(routes, suite, method, metric)
    nb, db = _route_sums(routes, suite, reference, metric)
    common = na.index.intersection(nb.index)
    if len(common) < 2:
        raise ValueError(f"paired comparison needs >= 2 common routes, got {len(common)}")
    a, b = na[common].to_numpy(float), nb[common].to_numpy(float)
    if da is None:
        data = (a - b,)

        def stat(d, axis=-1):
            return d.mean(axis=axis)
        va, vb = a.mean(), b.mean()
    else:
        ka, kb = da[common].to_numpy(float), db[common].to_numpy(float)
        data = (a, ka, b, kb)

        def stat(x, kx, y, ky, axis=-1):
            return x.sum(axis=axis) / np.maximum(kx.sum(axis=axis), MIN_KM) - \
                y.sum(axis=axis) / np.maximum(ky.sum(axis=axis), MIN_KM)
        va, vb = a.sum() / max(ka.sum(), MIN_KM), b.sum() / max(kb.sum(), MIN_KM)
    diff = float(va - vb)
    res = stats.bootstrap(data, stat, n_resamples=n_resamples, vectorized=True, paired=True,
                          confidence_level=confidence, method="percentile",
                          rng=np.random.default_rng(seed))
    dist = np.asarray(res.bootstrap_distribution)
    extreme = np.sum(np.abs(dist - diff) >= abs(diff) - 1e-12 * max(1.0, abs(diff)))
    p = float((1 + extreme) / (len(dist) + 1)) if diff != 0 else 1.0
    return {"metric": metric, "method": method, "reference": reference, "estimate": float(va),
            "reference_value": float(vb), "diff": diff, "ci_low": float(res.confidence_interval.low),
            "ci_high": float(res.confidence_interval.high), "p_value": min(1.0, p),
            "n_routes": int(len(common))}


def table_frame(results: Results, suite: str, methods=None, *, ci: bool = False, confidence=0.95,
                n_resamples=2000, metrics=METRICS) -> pd.DataFrame:
    """Per method (rows, in order): ``n_seeds`` (see `seed_count`) and per metric ``<metric>``,
    ``<metric>_std``, ``<metric>_n`` and, with ``ci``, ``<metric>_lo`` / ``<metric>_hi`` (route x
    seed bootstrap where route records exist, else a bootstrap over seeds)."""
    summ = summarize(results.runs, suite, metrics)
    methods = list(methods) if methods else results.methods(suite)
    have_routes = methods_with_routes(results, suite)
    rows = []
    for m in methods:
        s = summ[summ["method"] == m].set_index("metric")
        if s.empty:
            raise ValueError(f"no results for method {m!r} on suite {suite!r} "
                             f"(available: {', '.join(results.methods(suite)) or 'none'})")
        row = {"method": m, "n_seeds": seed_count(results.runs, suite, m, metrics)}
        for k in metrics:
            row[k], row[f"{k}_std"], row[f"{k}_n"] = s.at[k, "mean"], s.at[k, "std"], s.at[k, "n"]
            if ci:
                if m in have_routes:
                    _, lo, hi = bootstrap_ci(results.routes, suite, m, k, confidence=confidence,
                                             n_resamples=n_resamples)
                else:
                    g = results.runs[(results.runs["suite"] == suite) & (results.runs["method"] == m)]
                    lo, hi = seed_ci(g[k], confidence=confidence, n_resamples=n_resamples)
                row[f"{k}_lo"], row[f"{k}_hi"] = lo, hi
        rows.append(row)
    return pd.DataFrame(rows).set_index("method")


def seed_count(runs: pd.DataFrame, suite: str, method: str, metrics=METRICS) -> float:
    """How many training seeds the numbers of a method come from: the distinct seeds of its
    rows that have a value; NaN when a row has no seed (e.g. numbers copied from a paper)."""
    g = runs[(runs["suite"] == suite) & (runs["method"] == method)]
    g = g[g[list(metrics)].apply(pd.to_numeric, errors="coerce").notna().any(axis=1)]
    if g["seed"].isna().any():
        return np.nan
    return float(g["seed"].nunique())


def methods_with_routes(results: Results, suite: str) -> set:
    """Methods all of whose runs on ``suite`` have per-route records (so route-level CIs
    describe the same data as the means); the others get a bootstrap over seeds."""
    if not len(results.routes):
        return set()
    r = results.routes[results.routes["suite"] == suite]
    with_routes = set(zip(r["method"], r["run"]))
    runs = results.runs[results.runs["suite"] == suite]
    out = set()
    for m, g in runs.groupby("method"):
        if all((m, run) in with_routes for run in g["run"]):
            out.add(m)
    return out


def fmt(x, digits=2) -> str:
    return "--" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"
