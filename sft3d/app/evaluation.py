"""``sft3d eval``: pick the prediction source, score it with the dataset's rules, save the metrics table."""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import ConfigError, InputError
from ..eval.rules import METRIC_KEYS, evaluate, result_rows, rules_for
from ..eval.unit import predictions
from ..io.tables import METRICS_SCHEMA, write_table
from ..ops.association import AssociationEval
from ..pipeline import Pipeline
from .common import point_values
from .last import with_last
from .project import Options, open_pipeline

EVAL_DIR = "eval"  # <store>/eval/: metrics tables and the compare table


@dataclass
class EvalResult:
    acc: AssociationEval
    source: str
    table_path: Path
    note: str = ""  # which artifact, when it is the last run's rather than the default configuration's

    def summary(self) -> dict:
        """The paper's row: keys s_assoc_temp, iou_star, s_assoc, *_filtered, n_gt (NaN → None), at full
        precision (``--json`` is machine-readable; tables round for display)."""
        scores = self.acc.scores()
        out: dict[str, Any] = {k: (None if scores[k] != scores[k] else float(scores[k])) for k in METRIC_KEYS}
        out["n_gt"] = scores["n_gt"]
        out["n_gt_filtered"] = scores["n_gt_filtered"]
        out["n_scans"] = scores["n_scans"]
        out["source"] = self.source
        out["table"] = str(self.table_path)
        return out


def _save(pipe: Pipeline, acc: AssociationEval, source: str, slug: str) -> EvalResult:
    out = pipe.store.results_dir(EVAL_DIR) / f"{slug}.parquet"
    write_table(out, result_rows(acc, source, pipe.dataset.identity), METRICS_SCHEMA)
    return EvalResult(acc=acc, source=source, table_path=out)


ORACLE = (" (oracle ids)", "-oracle")  # what an oracle-association score adds to its source and table name


def evaluate_stage(pipe: Pipeline, stage: str, oracle_ids: bool = False) -> EvalResult:
    """Score a complete stage's per-point output with the rules of the pipeline's dataset preset."""
    rules = rules_for(pipe.dataset.options.get("preset"))
    acc = evaluate(_dataset_as_run(pipe, stage), point_values(pipe, stage, "score"), rules, oracle_ids=oracle_ids)
    art = pipe.artifact(stage)
    words, slug = ORACLE if oracle_ids else ("", "")
    return _save(pipe, acc, f"stage {stage} {art.short}{words}", f"{stage}-{art.short}{slug}")


def _dataset_as_run(pipe: Pipeline, stage: str) -> Any:
    """The dataset with the scans the run of ``stage`` (or of its upstreams) skipped left out again,
    so that eval scores what was run; a bad scan the run did not skip is still an error."""
    skipped = {
        s["file"]: s["problem"]
        for name in pipe.closure(stage)
        for s in (pipe.artifact(name).manifest() or {}).get("skipped", [])
    }
    if not skipped:
        return pipe.dataset.open()
    ref = dataclasses.replace(pipe.dataset, options={**pipe.dataset.options, "on_bad_scan": "skip"})
    return _SkippingAsRun(ref.open(), set(skipped))


class _SkippingAsRun:
    """A dataset opened with the skip policy whose sequences may skip only the files the run skipped."""

    def __init__(self, dataset: Any, skipped: set[str]):
        self._dataset = dataset
        self._skipped = skipped

    def __getattr__(self, name: str) -> Any:
        return getattr(self._dataset, name)

    def sequence(self, seq_id: str) -> Any:
        seq = self._dataset.sequence(seq_id)
        for bad in seq.skipped:
            if bad["file"] not in self._skipped:
                raise InputError(bad["file"], bad["problem"])
        return seq


def evaluate_dir(
    pipe: Pipeline, pred_dir: str | Path, oracle_ids: bool = False, pred_format: str = "auto"
) -> EvalResult:
    """Score a folder of predictions: sft3d's exports (``<sequence>/<scan>.seg`` or ``.label``) or
    UNIT's layouts (its predictions, its int16 segments: ``eval.unit``), ``pred_format`` "auto" telling
    them apart by their file names."""
    rules = rules_for(pipe.dataset.options.get("preset"))
    dataset = pipe.dataset.open()
    path = Path(pred_dir).resolve()
    fmt, preds = predictions(path, dataset, str(pipe.dataset.identity.get("adapter")), pred_format)
    acc = evaluate(dataset, preds, rules, oracle_ids=oracle_ids)
    words, slug = ORACLE if oracle_ids else ("", "")
    kind = "" if fmt == "sft3d" else f" ({fmt})"
    digest = hashlib.sha256(str(path).encode()).hexdigest()[:12]
    return _save(pipe, acc, f"dir {path}{kind}{words}", f"dir-{digest}{'' if fmt == 'sft3d' else '-' + fmt}{slug}")


def run_eval(
    pipe: Pipeline, pred_stage: str | None, pred_dir: str | None, oracle_ids: bool = False, pred_format: str = "auto"
) -> EvalResult:
    if (pred_stage is None) == (pred_dir is None):
        raise ConfigError("give exactly one of --pred-stage STAGE or --pred DIR")
    if pred_stage is not None:
        return evaluate_stage(pipe, pred_stage, oracle_ids)
    return evaluate_dir(pipe, pred_dir, oracle_ids, pred_format)


def evaluate_cmd(
    opts: Options, pred_stage: str | None, pred_dir: str | None, oracle_ids: bool = False, pred_format: str = "auto"
) -> EvalResult:
    """``sft3d eval``: a stage is scored as the last run built it unless --set / --config say otherwise;
    a folder (``--pred-dir``) in ``pred_format`` (see ``evaluate_dir``)."""
    chosen = with_last(opts, pred_stage) if pred_stage else None
    res = run_eval(open_pipeline(chosen.opts if chosen else opts), pred_stage, pred_dir, oracle_ids, pred_format)
    res.note = chosen.note if chosen else ""
    return res


@dataclass
class Comparison:
    """Two labelings of the same scans scored by the same rules: ``pred`` (e.g. the online model's)
    against ``ref`` (e.g. the pseudo-labels it learned from); ratio = pred / ref per metric."""

    pred: EvalResult
    ref: EvalResult

    def ratios(self) -> dict[str, float | None]:
        """Per metric key, pred / ref (None where either is undefined or ref is 0)."""
        a, b = self.pred.summary(), self.ref.summary()
        out: dict[str, float | None] = {}
        for k in METRIC_KEYS:
            x, y = a[k], b[k]
            out[k] = None if x is None or y is None or y == 0 else x / y
        return out

    def summary(self) -> dict:
        return {"pred": self.pred.summary(), "against": self.ref.summary(), "ratio": self.ratios()}


def compare_cmd(
    opts: Options,
    pred_stage: str | None,
    pred_dir: str | None,
    against_stage: str | None,
    against_dir: str | None,
    pred_format: str = "auto",
) -> Comparison:
    """``sft3d eval … --against STAGE`` (or ``--against-dir DIR``, its format told by its file names):
    both scored on the same dataset."""
    if (against_stage is None) == (against_dir is None):
        raise ConfigError("give exactly one of --against STAGE or --against-dir DIR")
    pred = evaluate_cmd(opts, pred_stage, pred_dir, pred_format=pred_format)
    ref = evaluate_cmd(opts, against_stage, against_dir)
    n_pred, n_ref = pred.acc.scores()["n_scans"], ref.acc.scores()["n_scans"]
    if n_pred != n_ref:
        raise ConfigError(f"the two labelings cover different scans ({pred.source}: {n_pred}, {ref.source}: {n_ref})")
    return Comparison(pred, ref)


def oracle_cmd(opts: Options, pred_stage: str | None, pred_dir: str | None, pred_format: str = "auto") -> Comparison:
    """``sft3d eval … --oracle-ids``: the prediction's segments with perfect association, against the
    prediction as it is (ratio ≥ 1 where the association loses what the segments hold)."""
    return Comparison(
        evaluate_cmd(opts, pred_stage, pred_dir, oracle_ids=True, pred_format=pred_format),
        evaluate_cmd(opts, pred_stage, pred_dir, pred_format=pred_format),
    )
