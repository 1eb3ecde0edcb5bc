"""Experiment definitions (``sft3d/experiments/*.toml``): read, checked whole, turned into ``--set`` lists.

Schema (every key but ``[[variant]]`` ``name`` is optional)::

    [experiment]
    title = "Components (Table IV)"      # the table's heading
    paper_table = "IV"                   # which of the paper's tables it reproduces
    about = "…"                          # one sentence under the heading
    kind = "accuracy"                    # or "efficiency" (latency, FPS, training time, memory, size)
    seeds = 1                            # fixes the number of seeds (else --seeds, default 3)
    test_sets = ["sim", "real"]          # held-out simulated data, the real scans (optional set)
    split = "test"                       # or "development": where a choice is made (sft3d/sim/splits.py)
    id_rules = ["link", "query"]         # infer.ids values every trained model is scored with (else the config's)
    paper = { s_per_scan = 0.49 }        # the paper's figures for the whole table (efficiency)

    [base]                               # overrides for every variant: one table per stage
    train = { consistency = true }

    [[variant]]
    name = "PCSS"                        # the row's name (unique)
    label = "…"                          # shown instead of the name
    baseline = "4D-Seg"                  # a `sft3d compare` baseline instead of a trained model
    requires = ["train.copy_paste"]      # parameters it needs; missing → listed as not run
    paper = { s_assoc_temp = 0.482 }     # the paper's numbers for this row
    [variant.train]                      # overrides of stage `train` (any stage: synth, infer, …)
    pcss = true

    [[claim]]                            # one of the paper's claims, judged on paired seeds
    text = "PCSS helps"                  # the claim in words
    better = "PCSS"                      # the variant the paper says scores higher …
    than = ["none"]                      # … than each of these (per seed: against the best of them)
    metric = "s_assoc_temp"              # optional (default s_assoc_temp; any of eval's scores, or a list)
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import stage_params
from ..errors import ConfigError
from ..eval.baselines import BASELINES
from ..eval.rules import METRIC_KEYS
from ..experiments import definition_paths
from ..params import build

EXPERIMENT_KEYS = {"title", "paper_table", "about", "kind", "seeds", "test_sets", "paper", "split", "id_rules"}
SPLITS = ("test", "development")  # which declared simulated split an experiment scores on
VARIANT_KEYS = {"name", "label", "baseline", "requires", "paper"}
KINDS = ("accuracy", "efficiency")
TEST_SETS = ("sim", "real")
CLAIM_KEYS = {"text", "better", "than", "metric"}
# the two id rules of `infer.ids`, as the tables name them
ID_RULE_WORDS = {
    "link": "ids linked scan to scan (infer.ids = link, the default)",
    "query": "the paper's id rule: a query keeps its id (infer.ids = query)",
}


@dataclass(frozen=True)
class Variant:
    name: str
    label: str
    sets: tuple[str, ...] = ()  # "stage.param=value", applied after [base]
    baseline: str | None = None
    requires: tuple[str, ...] = ()
    missing: tuple[str, ...] = ()  # of ``requires``, the parameters this version does not have
    paper: dict[str, float] = field(default_factory=dict)

    @property
    def trained(self) -> bool:
        return self.baseline is None

    @property
    def runnable(self) -> bool:
        return not self.missing

    def not_run_reason(self) -> str:
        return f"not run: needs {', '.join(self.missing)}, which is no parameter of this version"


@dataclass(frozen=True)
class Claim:
    """The paper says ``better`` scores higher than every variant in ``than`` (on each of ``metrics``)."""

    text: str
    better: str
    than: tuple[str, ...]
    metrics: tuple[str, ...] = ("s_assoc_temp",)


@dataclass(frozen=True)
class Experiment:
    name: str
    path: Path
    title: str
    paper_table: str = ""
    about: str = ""
    kind: str = "accuracy"
    seeds: int | None = None
    test_sets: tuple[str, ...] = TEST_SETS
    split: str = "test"
    base_sets: tuple[str, ...] = ()
    variants: tuple[Variant, ...] = ()
    paper: dict[str, float] = field(default_factory=dict)
    id_rules: tuple[str, ...] = ()  # empty: the configuration's infer.ids only
    claims: tuple[Claim, ...] = ()


def known_experiments() -> dict[str, Path]:
    return definition_paths()


def resolve_names(name: str) -> list[Path]:
    """``all`` (every shipped experiment), a shipped name, or a path to a TOML file."""
    known = known_experiments()
    if name == "all":
        return list(known.values())
    if name in known:
        return [known[name]]
    if name.endswith(".toml") or "/" in name:
        p = Path(name)
        if not p.is_file():
            raise ConfigError(f"{p}: experiment file not found")
        return [p]
    raise ConfigError(f"unknown experiment {name!r} (known: all, {', '.join(known)}; or a path to a .toml file)")


def load(path: Path) -> Experiment:
    """An experiment file, every variant's overrides validated against the stages' parameters."""
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    unknown = set(doc) - {"experiment", "base", "variant", "claim"}
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {sorted(unknown)} (known: experiment, base, variant, claim)")
    head = _table(doc.get("experiment", {}), path, "[experiment]")
    _only(head, EXPERIMENT_KEYS, path, "[experiment]")
    base_sets = _stage_sets(_table(doc.get("base", {}), path, "[base]"), path, "[base]")
    variants = doc.get("variant", [])
    if not isinstance(variants, list) or not variants:
        raise ConfigError(f"{path}: no [[variant]] tables (an experiment needs at least one variant)")
    out = [_variant(v, path, i) for i, v in enumerate(variants)]
    names = [v.name for v in out]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"{path}: variant name(s) {', '.join(twice)} given more than once")
    claims = doc.get("claim", [])
    if not isinstance(claims, list):
        raise ConfigError(f"{path}: claim must be a list of [[claim]] tables")
    found = tuple(_claim(c, path, i, out) for i, c in enumerate(claims))
    return _experiment(path, head, base_sets, tuple(out), found)


def _claim(c: Any, path: Path, i: int, variants: list[Variant]) -> Claim:
    where = f"[[claim]] #{i + 1}"
    c = _table(c, path, where)
    _only(c, CLAIM_KEYS, path, where)
    text, better, than = c.get("text"), c.get("better"), c.get("than")
    if isinstance(than, str):
        than = [than]
    if not isinstance(text, str) or not text.strip():
        raise ConfigError(f"{path}: {where} has no text (the claim in words)")
    if (
        not isinstance(better, str)
        or not isinstance(than, list)
        or not than
        or not all(isinstance(t, str) for t in than)
    ):
        raise ConfigError(f'{path}: {where}: give better = "VARIANT" and than = ["VARIANT", …]')
    names = [v.name for v in variants]
    unknown = [n for n in (better, *than) if n not in names]
    if unknown:
        raise ConfigError(f"{path}: {where}: unknown variant(s) {', '.join(unknown)} (variants: {', '.join(names)})")
    if better in than:
        raise ConfigError(f"{path}: {where}: {better!r} is compared with itself")
    metrics = c.get("metric", "s_assoc_temp")
    metrics = [metrics] if isinstance(metrics, str) else metrics
    if not isinstance(metrics, list) or not metrics or any(m not in METRIC_KEYS for m in metrics):
        raise ConfigError(f"{path}: {where}: metric = {c.get('metric')!r} (choose from {', '.join(METRIC_KEYS)})")
    return Claim(text.strip(), better, tuple(than), tuple(metrics))


def _experiment(
    path: Path, head: dict, base_sets: tuple[str, ...], variants: tuple[Variant, ...], claims: tuple[Claim, ...] = ()
) -> Experiment:
    kind = head.get("kind", "accuracy")
    if kind not in KINDS:
        raise ConfigError(f"{path}: [experiment] kind = {kind!r} (choose from {', '.join(KINDS)})")
    seeds = head.get("seeds")
    if seeds is not None and (not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1):
        raise ConfigError(f"{path}: [experiment] seeds = {seeds!r} (a whole number ≥ 1)")
    test_sets = head.get("test_sets", list(TEST_SETS))
    if not isinstance(test_sets, list) or not test_sets or any(t not in TEST_SETS for t in test_sets):
        raise ConfigError(f"{path}: [experiment] test_sets = {test_sets!r} (a list of {', '.join(TEST_SETS)})")
    split = head.get("split", "test")
    if split not in SPLITS:
        raise ConfigError(f"{path}: [experiment] split = {split!r} (choose from {', '.join(SPLITS)})")
    if split == "development" and "real" in test_sets:
        raise ConfigError(
            f"{path}: a development experiment scores the development sequence only (the real scans are a test set)"
        )
    if kind == "efficiency" and any(not v.trained for v in variants):
        raise ConfigError(f"{path}: an efficiency experiment measures trained models only (no baseline variants)")
    id_rules = _id_rules(head.get("id_rules", []), path, kind, variants, base_sets)
    if claims and kind == "efficiency":
        raise ConfigError(f"{path}: an efficiency experiment has no claims (it measures cost, not scores)")
    return Experiment(
        name=path.stem,
        path=path,
        title=str(head.get("title", path.stem)),
        paper_table=str(head.get("paper_table", "")),
        about=str(head.get("about", "")),
        kind=kind,
        seeds=seeds,
        test_sets=tuple(test_sets),
        split=split,
        base_sets=base_sets,
        variants=variants,
        paper=_numbers(head.get("paper", {}), path, "[experiment] paper"),
        id_rules=tuple(id_rules),
        claims=claims,
    )


def _id_rules(
    id_rules: Any, path: Path, kind: str, variants: tuple[Variant, ...], base_sets: tuple[str, ...]
) -> list[str]:
    if (
        not isinstance(id_rules, list)
        or not all(isinstance(r, str) and r in ID_RULE_WORDS for r in id_rules)
        or len(set(id_rules)) < len(id_rules)
    ):
        raise ConfigError(
            f"{path}: [experiment] id_rules = {id_rules!r} (a list of {', '.join(ID_RULE_WORDS)}, each once)"
        )
    if id_rules and kind == "efficiency":
        raise ConfigError(f"{path}: an efficiency experiment takes no id_rules (it measures cost, not scores)")
    fixed = [v.name for v in variants if any(s.startswith("infer.ids=") for s in v.sets)]
    if id_rules and (fixed or any(s.startswith("infer.ids=") for s in base_sets)):
        raise ConfigError(
            f"{path}: id_rules scores every model with each rule: no variant or [base] sets infer.ids "
            f"({', '.join(fixed) or '[base]'} does)"
        )
    return id_rules


def _variant(v: Any, path: Path, i: int) -> Variant:
    where = f"[[variant]] #{i + 1}"
    v = _table(v, path, where)
    name = v.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"{path}: {where} has no name")
    where = f"variant {name!r}"
    stages = set(stage_params())
    _only(v, VARIANT_KEYS | stages, path, where)
    requires = v.get("requires", [])
    if not isinstance(requires, list) or not all(isinstance(r, str) and "." in r for r in requires):
        raise ConfigError(f'{path}: {where}: requires = {requires!r} (a list like ["train.copy_paste"])')
    missing = tuple(r for r in requires if not _has_parameter(r))
    overrides = {k: val for k, val in v.items() if k in stages}
    baseline = v.get("baseline")
    if baseline is not None and baseline not in BASELINES:
        raise ConfigError(f"{path}: {where}: unknown baseline {baseline!r} (choose from {', '.join(BASELINES)})")
    if baseline is not None and not BASELINES[baseline].reproduced:
        raise ConfigError(f"{path}: {where}: baseline {baseline!r} is {BASELINES[baseline].note}")
    if baseline is not None and overrides:
        raise ConfigError(f"{path}: {where}: a baseline variant takes no stage overrides (they are the baseline's)")
    # a variant that cannot run is not validated against parameters that do not exist
    sets = _stage_sets(overrides, path, where, validate=not missing)
    return Variant(
        name=name,
        label=str(v.get("label", name)),
        sets=sets,
        baseline=baseline,
        requires=tuple(requires),
        missing=missing,
        paper=_numbers(v.get("paper", {}), path, f"{where} paper"),
    )


def _has_parameter(dotted: str) -> bool:
    stage, _, param = dotted.partition(".")
    cls = stage_params().get(stage)
    return cls is not None and param in cls.model_fields


def _stage_sets(tables: dict, path: Path, where: str, validate: bool = True) -> tuple[str, ...]:
    known = stage_params()
    sets = []
    for stage, values in tables.items():
        if stage not in known:
            raise ConfigError(f"{path}: {where}: unknown stage {stage!r} (stages: {', '.join(known)})")
        values = _table(values, path, f"{where} [{stage}]")
        if validate:
            build(known[stage], None, values, stage, f"{path}: {where}")
        sets += [f"{stage}.{k}={_as_set_value(v)}" for k, v in values.items()]
    return tuple(sets)


def _as_set_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return ",".join(_as_set_value(x) for x in v)
    return str(v)


def _table(v: Any, path: Path, where: str) -> dict:
    if not isinstance(v, dict):
        raise ConfigError(f"{path}: {where} must be a table")
    return v


def _only(table: dict, allowed: set[str], path: Path, where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{path}: {where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(allowed))})")


def _numbers(v: Any, path: Path, where: str) -> dict[str, float]:
    v = _table(v, path, where)
    bad = [k for k, x in v.items() if not isinstance(x, int | float) or isinstance(x, bool)]
    if bad:
        raise ConfigError(f"{path}: {where}: {', '.join(bad)} must be numbers")
    return {k: float(x) for k, x in v.items()}
