"""Glue for ``sft3d eval``: pick the prediction source, score it, save the metrics table in the store."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from .errors import ConfigError, PipelineError
from .evaluate import METRIC_KEYS, RULES, evaluate, predictions_from_dir, result_rows
from .io.tables import METRICS_SCHEMA, write_table
from .ops.association import AssociationEval
from .pipeline import Pipeline


@dataclass
class EvalResult:
    acc: AssociationEval
    source: str
    table_path: Path

    def summary(self) -> dict:
        """The paper's row: keys s_assoc_temp, iou_star, s_assoc, *_filtered, n_gt (NaN → None)."""
        scores = self.acc.scores()
        out = {k: (None if scores[k] != scores[k] else round(scores[k], 6)) for k in METRIC_KEYS}
        out["n_gt"] = scores["n_gt"]
        out["n_gt_filtered"] = scores["n_gt_filtered"]
        out["n_scans"] = scores["n_scans"]
        out["source"] = self.source
        out["table"] = str(self.table_path)
        return out


def run_eval(pipe: Pipeline, pred_stage: str | None, pred_dir: str | None) -> EvalResult:
    """Score a stage's output or a folder of exports with the rules of the pipeline's dataset preset."""
    if (pred_stage is None) == (pred_dir is None):
        raise ConfigError("give exactly one of --pred-stage STAGE or --pred DIR")
    rules = RULES.get(pipe.dataset.options.get("preset", "semantickitti"), RULES["semantickitti"])
    dataset = pipe.dataset.open()
    if pred_stage is not None:
        art = pipe.artifact(pred_stage)
        if not art.is_complete():
            raise PipelineError(f"{pred_stage} is {pipe.status_of(pred_stage).label()} for the current "
                                f"configuration: run `sft3d run {pred_stage}` first")
        try:
            preds = pipe.stages[pred_stage].scan_values(art, pipe.units(pred_stage))
            acc = evaluate(dataset, preds, rules)
        except NotImplementedError:
            raise PipelineError(f"stage {pred_stage!r} has no per-point output to score") from None
        source, slug = f"stage {pred_stage} {art.short}", f"{pred_stage}-{art.short}"
    else:
        path = Path(pred_dir).resolve()
        acc = evaluate(dataset, predictions_from_dir(path, dataset), rules)
        source, slug = f"dir {path}", "dir-" + hashlib.sha256(str(path).encode()).hexdigest()[:12]
    out = pipe.store.root / "eval" / f"{slug}.parquet"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_table(out, result_rows(acc, source, pipe.dataset.identity), METRICS_SCHEMA)
    return EvalResult(acc=acc, source=source, table_path=out)
