"""The ``sft3d`` command line: a few lines per command over the library."""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
from pathlib import Path

import click

from .errors import Sft3dError
from .project import Options, open_pipeline, store_path


class Sft3dGroup(click.Group):
    """Turns library errors into one line on stderr and their exit code, never a traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except Sft3dError as e:
            click.echo(f"error: {e}", err=True)
            ctx.exit(e.exit_code)
        except KeyboardInterrupt:
            click.echo("interrupted: finished units are kept; run the same command again to resume", err=True)
            ctx.exit(130)


def _global_options(f, skip: tuple[str, ...] = ()):
    """The options every command takes (also accepted before the command name)."""
    options = [
        click.option("--store", type=click.Path(file_okay=False), default=None,
                     help="Artifact store directory [default: ./artifacts]."),
        click.option("--dataset", default=None, help="Dataset preset / adapter: semantickitti (default), sim."),
        click.option("--root", type=click.Path(), default=None, help="Dataset root (e.g. the folder holding sequences/)."),
        click.option("--sequences", default=None, help="Comma-separated sequence ids, e.g. 00,01 [default: all]."),
        click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
                     help="TOML file: [dataset] name/root/sequences, store, and one table per stage."),
        click.option("--set", "sets", multiple=True, metavar="STAGE.PARAM=VALUE",
                     help="Override one parameter (repeatable), e.g. --set ground.sensor_height=1.8."),
    ]
    names = ["store", "dataset", "root", "sequences", "config", "set"]
    for name, opt in reversed(list(zip(names, options))):
        if name not in skip:
            f = opt(f)
    return f


def _global_options_but_sequences(f):
    return _global_options(f, skip=("sequences",))


def _options(ctx: click.Context, store, dataset, root, sequences, config_file, sets, on_bad_scan="fail") -> Options:
    mine = Options(store, dataset, root, sequences, config_file, tuple(sets), on_bad_scan)
    return mine.merged(ctx.obj or Options())


def with_options(f):
    """Collect the global options of a command into one ``Options`` passed as ``opts``."""
    @_global_options
    @click.pass_context
    @functools.wraps(f)
    def wrapper(ctx, store, dataset, root, sequences, config_file, sets, **kwargs):
        on_bad = kwargs.pop("on_bad_scan", "fail")
        return f(_options(ctx, store, dataset, root, sequences, config_file, sets, on_bad), **kwargs)
    return wrapper


@click.group(cls=Sft3dGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@_global_options
@click.version_option(package_name="sft3d")
@click.pass_context
def main(ctx, store, dataset, root, sequences, config_file, sets):
    """Turn unlabeled LiDAR sequences into training data for unsupervised online 3D instance segmentation.

    \b
    Example:
        sft3d run ground --root ../shared/data/semkitti-seq00-0to5
    """
    ctx.obj = Options(store, dataset, root, sequences, config_file, tuple(sets))


@main.command()
@click.argument("stage")
@click.option("-j", "--jobs", type=int, default=1, show_default=True, help="Worker processes (or cluster workers).")
@click.option("--executor", type=click.Choice(["serial", "local", "dask", "ray"]), default=None,
              help="Where units run [default: serial, or local with -j > 1].")
@click.option("--address", default=None, help="Dask scheduler or Ray cluster address (default: start a local one).")
@click.option("--shard", default=None, metavar="I/N", help="Run only slice I of N (0-based) of the units, e.g. for a SLURM array.")
@click.option("--on-bad-scan", type=click.Choice(["fail", "skip"]), default="fail", show_default=True,
              help="A bad scan stops the run (fail) or is left out and listed in the manifest (skip).")
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
@with_options
def run(opts, stage, jobs, executor, address, shard, quiet):
    """Run STAGE and whatever it needs upstream; finished units are kept, so a rerun resumes.

    \b
    Example:
        sft3d run ground --root ../shared/data/semkitti-seq00-0to5 -j 2
    """
    from .pipeline import ExecutorSpec, Shard
    from .pipeline.progress import progress_for

    pipe = open_pipeline(opts)
    spec = ExecutorSpec.from_options(executor, jobs, address)
    with progress_for(quiet) as progress:
        outcomes = pipe.run(stage, spec, Shard.parse(shard) if shard else None, progress)
    for name, outcome in outcomes.items():
        art = pipe.artifact(name)
        word = {"fresh": "already fresh", "ran": "complete", "partial": "partial"}[outcome]
        click.echo(f"{name}: {word}  {art.path}")


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
@with_options
def status(opts, as_json):
    """Show every stage as FRESH, PARTIAL k/n, STALE (with the cause) or MISSING.

    \b
    Example:
        sft3d status --root ../shared/data/semkitti-seq00-0to5 --set ground.sensor_height=1.8
    """
    rows = open_pipeline(opts).status()
    if as_json:
        click.echo(json.dumps([r.__dict__ | {"label": r.label()} for r in rows], indent=2))
        return
    from rich.console import Console
    from .report import print_status

    print_status(Console(), rows)


@main.command()
@click.argument("stage")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of tables.")
@click.option("--fp", default=None, help="Fingerprint prefix of the artifact (default: the current configuration's).")
@with_options
def inspect(opts, stage, as_json, fp):
    """Show an artifact: manifest, parameters, arrays, tables, per-unit and per-scan statistics.

    \b
    Example:
        sft3d inspect ground --root ../shared/data/semkitti-seq00-0to5 --json
    """
    from .inspect_artifact import describe, find_artifact
    from .pipeline import Store

    pipe = None
    if fp is None and (opts.root or opts.config):
        pipe = open_pipeline(opts)
    store = pipe.store if pipe else Store(store_path(opts))
    info = describe(find_artifact(store, stage, fp, pipe))
    if as_json:
        click.echo(json.dumps(info, indent=2, sort_keys=True))
        return
    from rich.console import Console
    from .report import print_inspect

    print_inspect(Console(), info)


@main.command()
@click.argument("stage")
@with_options
def commit(opts, stage):
    """Complete STAGE once all its units exist (after sharded runs, e.g. a SLURM array).

    \b
    Example:
        sft3d commit ground --root /data/kitti
    """
    pipe = open_pipeline(opts)
    manifest = pipe.commit(stage)
    click.echo(f"{stage}: complete ({manifest['n_units']} units)  {pipe.artifact(stage).path}")


@main.command()
@click.option("--dry-run", is_flag=True, help="Only list what would be removed.")
@click.option("--drop-baselines", is_flag=True, help="Also remove the baselines' artifacts (kept by default).")
@with_options
def gc(opts, dry_run, drop_baselines):
    """Remove artifacts the current configuration does not use, and abandoned temporary units.

    The baselines of `sft3d compare` on the same data are kept unless --drop-baselines.

    \b
    Example:
        sft3d gc --root ../shared/data/semkitti-seq00-0to5 --dry-run
    """
    pipe = open_pipeline(opts)
    keep = []
    if not drop_baselines:
        from .baselines import BASELINES, baseline_pipeline

        keep = [baseline_pipeline(pipe, b, tuple(opts.sets)) for b in BASELINES.values()]
    found = pipe.gc(dry_run=dry_run, also_keep=keep)
    total = sum(size for _, size, _ in found)
    for path, size, why in found:
        click.echo(f"{'would remove' if dry_run else 'removed'} {path}  ({size / 1e6:.1f} MB, {why})")
    click.echo(f"{len(found)} item(s), {total / 1e6:.1f} MB{' (dry run)' if dry_run else ' freed'}")


@main.command()
@click.argument("stage")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Output folder.")
@click.option("--format", "fmt", type=click.Choice(["seg", "label"]), default="seg", show_default=True,
              help="seg: int32 per point; label: SemanticKITTI uint32, value in the high 16 bits.")
@with_options
def export(opts, stage, out_dir, fmt):
    """Write STAGE's per-point values as one file per scan: OUT/<sequence>/<scan>.seg (or .label).

    `export train` writes the trained model instead (weights.safetensors + config.json).

    \b
    Example:
        sft3d export ground --root ../shared/data/semkitti-seq00-0to5 --out exports/ground
    """
    from .errors import PipelineError
    from .io.export import export_scans

    pipe = open_pipeline(opts)
    if stage == "train":
        from .training import export_model

        n = export_model(pipe, Path(out_dir))
        click.echo(f"train: wrote the model ({n} files) to {out_dir}  (sft3d infer --model {out_dir})")
        return
    art = pipe.artifact(stage)
    if not art.is_complete():
        st = pipe.status_of(stage)
        raise PipelineError(f"{stage} is {st.label()} for the current configuration: run `sft3d run {stage}` first")
    units = pipe.units(stage)
    try:
        items = pipe.stages[stage].scan_values(art, units)
        n = export_scans(items, Path(out_dir), fmt)
    except NotImplementedError:
        raise PipelineError(f"stage {stage!r} has no per-point output to export") from None
    click.echo(f"{stage}: wrote {n} .{fmt} files under {out_dir}")
    trees = pipe.stages[stage].export_tree(pipe.context(stage), units, Path(out_dir))
    if trees:
        click.echo(f"{stage}: wrote {trees} scans as a SemanticKITTI tree under {Path(out_dir) / 'sequences'}")


@main.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="exports/link", show_default=True,
              help="Where the pseudo-labels are exported (OUT/<sequence>/<scan>.seg).")
@click.option("--format", "fmt", type=click.Choice(["seg", "label"]), default="seg", show_default=True)
@click.option("-j", "--jobs", type=int, default=1, show_default=True, help="Worker processes (or cluster workers).")
@click.option("--executor", type=click.Choice(["serial", "local", "dask", "ray"]), default=None)
@click.option("--address", default=None, help="Dask scheduler or Ray cluster address.")
@click.option("--on-bad-scan", type=click.Choice(["fail", "skip"]), default="fail", show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@with_options
def pseudolabels(opts, out_dir, fmt, jobs, executor, address, as_json):
    """Run ground → aggregate → cluster → link, export the pseudo-labels and summarise the run.

    \b
    Example:
        sft3d pseudolabels --dataset sim --root data/sim -j 2 --out exports/link
    """
    from .io.export import export_scans
    from .pipeline import ExecutorSpec
    from .pipeline.progress import progress_for
    from .summary import pseudolabel_summary

    pipe = open_pipeline(opts)
    with progress_for(as_json) as progress:
        pipe.run("link", ExecutorSpec.from_options(executor, jobs, address), None, progress)
    n = export_scans(pipe.stages["link"].scan_values(pipe.artifact("link"), pipe.units("link")), Path(out_dir), fmt)
    scores = None
    dataset = pipe.dataset.open()
    if all(dataset.sequence(s).has_labels for s in dataset.sequence_ids):
        from .scoring import run_eval

        scores = run_eval(pipe, "link", None).summary()
    summary = pseudolabel_summary(pipe, scores)
    summary["exported"] = {"files": n, "folder": str(out_dir), "format": fmt}
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    from rich.console import Console
    from .report import print_pseudolabel_summary

    print_pseudolabel_summary(Console(), summary)


@main.command()
@click.option("--n-objects", type=int, default=600, show_default=True, help="Objects sampled per synthetic sequence.")
@click.option("--sequences", "n_sequences", type=int, default=1, show_default=True, help="Synthetic sequences to build.")
@click.option("--length", type=int, default=40, show_default=True, help="Scans per synthetic sequence.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("-j", "--jobs", type=int, default=1, show_default=True, help="Worker processes (or cluster workers).")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@_global_options_but_sequences
@click.pass_context
def synth(ctx, store, dataset, root, config_file, sets, n_objects, n_sequences, length, seed, jobs, as_json):
    """Build synthetic sequences: database objects pasted collision-free into base windows.

    The base dataset's sequences can be chosen before the command: sft3d --sequences 00 synth ...

    \b
    Example:
        sft3d synth --n-objects 600 --sequences 2 --length 40 --seed 0 --root data/sim
    """
    from .pipeline import ExecutorSpec
    from .pipeline.progress import progress_for

    extra = (f"synth.n_objects={n_objects}", f"synth.n_sequences={n_sequences}", f"synth.length={length}", f"synth.seed={seed}")
    opts = _options(ctx, store, dataset, root, None, config_file, tuple(sets) + extra)
    pipe = open_pipeline(opts)
    with progress_for(as_json) as progress:
        pipe.run("synth", ExecutorSpec.from_options(None, jobs, None), None, progress)
    summary = pipe.artifact("synth").manifest()["summary"]
    summary["path"] = str(pipe.artifact("synth").path)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    for note in summary["notes"]:
        click.echo(f"note: {note}")
    rejected = ", ".join(f"{k} {v}" for k, v in summary["rejected"].items() if v)
    click.echo(f"synth: {summary['n_accepted']} of {summary['n_sampled']} sampled objects placed in "
               f"{summary['n_sequences']} sequence(s); rejected: {rejected or 'none'}")
    click.echo(f"synth: {summary['path']}  (sft3d export synth --out DIR writes SemanticKITTI trees)")


@main.command()
@click.option("--methods", default="4D-Seg,4D-Seg++,TARL-Seg,TARL-Seg++", show_default=True,
              help="Comma-separated baselines to run and score.")
@click.option("-j", "--jobs", type=int, default=1, show_default=True, help="Worker processes (or cluster workers).")
@click.option("--executor", type=click.Choice(["serial", "local", "dask", "ray"]), default=None)
@click.option("--address", default=None, help="Dask scheduler or Ray cluster address.")
@click.option("--json", "as_json", is_flag=True, help="Print the rows as JSON.")
@with_options
def compare(opts, methods, jobs, executor, address, as_json):
    """Run the paper's baselines on the dataset and print one table like the paper's Table I.

    Also writes <store>/eval/compare.md and compare.parquet.

    \b
    Example:
        sft3d compare --dataset sim --root data/sim -j 2 --methods 4D-Seg,4D-Seg++
    """
    from .baselines import compare as run_compare, rows_to_markdown, write_compare
    from .pipeline import ExecutorSpec
    from .pipeline.progress import progress_for

    pipe = open_pipeline(opts)
    names = [m.strip() for m in methods.split(",") if m.strip()]
    with progress_for(as_json) as progress:
        rows = run_compare(pipe, names, ExecutorSpec.from_options(executor, jobs, address), tuple(opts.sets), progress)
    md, pq_path = write_compare(rows, pipe.store.root / "eval")
    if as_json:
        click.echo(json.dumps([{"method": r.method, "online": r.online, **r.scores, "seconds": r.seconds} for r in rows], indent=2))
        return
    click.echo(rows_to_markdown(rows), nl=False)
    click.echo(f"written: {md} and {pq_path}", err=True)


@main.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Dataset root to write.")
@click.option("--sequences", "n_sequences", type=int, default=1, show_default=True, help="Number of sequences (00, 01, …).")
@click.option("--scans", "n_scans", type=int, default=120, show_default=True, help="Scans per sequence (10 Hz).")
@click.option("--seed", type=int, default=0, show_default=True, help="Same seed, same bytes.")
@click.option("--trajectory", type=click.Path(dir_okay=False, exists=True), default=None,
              help="Drive along a KITTI poses.txt (camera frame) instead of a generated street.")
@click.option("--calib", type=click.Path(dir_okay=False, exists=True), default=None,
              help="calib.txt with the Tr of --trajectory [default: KITTI's axis convention].")
@click.option("--start", type=int, default=0, show_default=True, help="First row of --trajectory to use.")
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
def simulate(out_dir, n_sequences, n_scans, seed, trajectory, calib, start, quiet):
    """Write simulated LiDAR sequences with exact labels as a SemanticKITTI tree.

    Takes no pipeline options: it writes a dataset, not an artifact.

    \b
    Example:
        sft3d simulate --out data/sim --sequences 2 --scans 120 --seed 0
    """
    from .sim.writer import read_kitti_trajectory, simulate as write_sim

    traj = read_kitti_trajectory(Path(trajectory), Path(calib) if calib else None, start, n_scans) if trajectory else None
    total = n_sequences * n_scans
    done = [0]

    def progress(seq_id, i):
        done[0] += 1
        if not quiet and (done[0] % 20 == 0 or done[0] == total):
            click.echo(f"simulate: {done[0]}/{total} scans (sequence {seq_id})", err=True)

    ids = write_sim(Path(out_dir), n_sequences, n_scans, seed, traj, progress)
    click.echo(f"wrote {len(ids)} sequence(s) × {n_scans} scans under {Path(out_dir) / 'sequences'}")


@main.command()
@click.argument("stage")
@click.option("--sequence", default=None, help="Sequence to show [default: the first].")
@click.option("--scan", "scans", default="0", show_default=True, help="Scan index, or a slice like 0:40:5 for a series.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False), default=None,
              help="PNG (a grid for a series) or .gif (animated) to write.")
@click.option("--beside-gt", is_flag=True, help="The ground truth in a panel beside each scan.")
@click.option("--validmap", "show_validmap", is_flag=True, help="Overlay the scan's valid ground cells.")
@click.option("--boxes", "show_boxes", is_flag=True, help="Overlay placed-object boxes (synth).")
@click.option("--range", "extent", type=float, default=50.0, show_default=True, help="Half-width of the view, metres.")
@click.option("--rrd", type=click.Path(dir_okay=False), default=None, help="Also write a rerun recording (viz extra).")
@click.option("--show", is_flag=True, help="Open an interactive open3d window (viz extra).")
@with_options
def view(opts, stage, sequence, scans, out_path, beside_gt, show_validmap, show_boxes, extent, rrd, show):
    """Bird's-eye pictures of a stage's per-point output: ids in stable colours, ground grey.

    \b
    Example:
        sft3d view link --root data/sim --sequence 00 --scan 12 --beside-gt --out scan.png
    """
    from .errors import ConfigError
    from .viz.views import build_views, render_gif, render_png, show_open3d, write_rrd

    if not (out_path or rrd or show):
        raise ConfigError("give --out FILE.png|.gif, --rrd FILE.rrd or --show")
    pipe = open_pipeline(opts)
    if sequence is None:
        sequence = pipe.units("synth")[0] if stage == "synth" else pipe.dataset.identity["sequences"][0]
    rows = build_views(pipe, stage, sequence, scans, beside_gt, show_validmap, show_boxes)
    if out_path:
        written = render_gif(rows, Path(out_path), extent) if out_path.endswith(".gif") else render_png(rows, Path(out_path), extent)
        click.echo(f"wrote {written} ({len(rows)} scan(s))")
    if rrd:
        click.echo(f"wrote {write_rrd(rows, Path(rrd))}")
    if show:
        show_open3d(rows)


@main.command()
@click.option("--preset", type=click.Choice(["tiny", "paper"]), default=None,
              help="Model size: tiny (CPU, 0.3 m voxels) or paper (GPU, 0.15 m) [default: train.preset, tiny].")
@click.option("--steps", type=int, default=None, help="Optimisation steps over both stages [default: train.steps].")
@click.option("--device", default=None, help="cpu or cuda [default: train.device, cpu].")
@click.option("-j", "--jobs", type=int, default=1, show_default=True, help="Workers for the upstream stages.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@with_options
def train(opts, preset, steps, device, jobs, as_json):
    """Train the online segmenter on the pseudo-labels (and synthetic sequences), resumably.

    Runs whatever is missing upstream (ground … link, validmap, objects, synth) first. A killed or
    interrupted run continues from its last checkpoint when the same command is run again.

    \b
    Example:
        sft3d train --dataset sim --root data/sim --preset tiny --steps 1500
    """
    from .pipeline import ExecutorSpec
    from .pipeline.progress import progress_for
    from .training import train_model

    extra = tuple(f"train.{k}={v}" for k, v in (("preset", preset), ("steps", steps), ("device", device)) if v is not None)
    opts = dataclasses.replace(opts, sets=tuple(opts.sets) + extra)
    pipe = open_pipeline(opts)
    with progress_for(as_json) as progress:
        summary = train_model(pipe, progress, ExecutorSpec.from_options(None, jobs, None))
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    click.echo(f"train: {summary['steps']} steps, loss {summary['first_loss']:.4f} → {summary['final_loss']:.4f}, "
               f"{summary['parameters'] / 1e6:.2f} M parameters")
    click.echo(f"train: model in {summary['model']}  (sft3d export train --out DIR copies it)")


@main.command()
@click.option("--model", "model_dir", type=click.Path(file_okay=False), default=None,
              help="A model folder from `sft3d export train` [default: this store's trained model].")
@click.option("--device", default=None, help="cpu or cuda [default: infer.device, cpu].")
@click.option("-j", "--jobs", type=int, default=1, show_default=True, help="Sequences in parallel.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@with_options
def infer(opts, model_dir, device, jobs, as_json):
    """Run a trained model online over every sequence (scan t sees only scans up to t) and score it.

    Writes labels in the schema of `link`, so eval, export, view and compare read them the same way.

    \b
    Example:
        sft3d infer --dataset sim --root data/sim_test --model models/tiny
    """
    from .pipeline import ExecutorSpec
    from .pipeline.progress import progress_for
    from .training import infer_sequences

    extra = tuple(f"infer.{k}={v}" for k, v in (("model", model_dir and str(Path(model_dir).resolve())),
                                                ("device", device)) if v)
    opts = dataclasses.replace(opts, sets=tuple(opts.sets) + extra)
    pipe = open_pipeline(opts)
    with progress_for(as_json) as progress:
        summary = infer_sequences(pipe, progress, ExecutorSpec.from_options(None, jobs, None))
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    click.echo(f"infer: {summary['n_scans']} scans, {summary['n_ids']} instance ids  {summary['artifact']}")
    if "scores" in summary:
        from rich.console import Console
        from .report import print_eval
        from .scoring import run_eval

        print_eval(Console(), run_eval(pipe, "infer", None))


@main.command("eval")
@click.option("--pred-stage", default=None, help="Score a pipeline stage's per-point output (current configuration).")
@click.option("--pred", "pred_dir", type=click.Path(file_okay=False), default=None,
              help="Score a folder of exports: PRED/<sequence>/<scan>.seg or .label.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
@with_options
def eval_(opts, pred_stage, pred_dir, as_json):
    """Score instance labels against ground truth: S_assoc^temp, IoU*, S_assoc, unfiltered and filtered.

    \b
    Example:
        sft3d eval --root ../shared/data/semkitti-seq00-0to5 --pred exports/link
    """
    from .scoring import run_eval

    result = run_eval(open_pipeline(opts), pred_stage, pred_dir)
    if as_json:
        click.echo(json.dumps(result.summary(), indent=2))
        return
    from rich.console import Console
    from .report import print_eval

    print_eval(Console(), result)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
