"""The ``sft3d`` command line: parsing and printing only; each command calls one ``sft3d.app`` function.

Adding a command: write the workflow as a function in ``sft3d/app/``, then a ``@main.command()`` here
that collects its options (``@with_options`` for the global ones, ``@executor_options`` and
``@json_option`` where they apply), calls the function and prints what it returns.
"""

from __future__ import annotations

import functools
import json
import math
import signal
import sys
import threading
from pathlib import Path

import click

from .app.project import Options
from .errors import IO_EXIT_CODE, Sft3dError, Terminated, os_error_line, raise_terminated


class Sft3dGroup(click.Group):
    """Turns library errors into one line on stderr and their exit code, never a traceback."""

    def invoke(self, ctx: click.Context):
        try:
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, raise_terminated)
            return super().invoke(ctx)
        except Sft3dError as e:
            click.echo(f"error: {e}", err=True)
            ctx.exit(e.exit_code)
        except Terminated:
            click.echo("terminated (SIGTERM): finished work is kept; run the same command again to resume", err=True)
            ctx.exit(143)
        except KeyboardInterrupt:
            click.echo("interrupted: finished units are kept; run the same command again to resume", err=True)
            ctx.exit(130)
        except OSError as e:  # read-only store, full disk, ulimit -f: nothing partial is ever complete
            click.echo(f"error: {os_error_line(e)}", err=True)
            ctx.exit(IO_EXIT_CODE)


GLOBAL_OPTIONS = [
    click.option(
        "--store",
        type=click.Path(file_okay=False),
        default=None,
        help="Artifact store directory [default: ./artifacts].",
    ),
    click.option(
        "--dataset",
        default=None,
        help="Dataset preset: semantickitti (default), sim (simulated), nuscenes, pandaset, synthetic.",
    ),
    click.option("--root", type=click.Path(), default=None, help="Dataset root (e.g. the folder holding sequences/)."),
    click.option("--sequences", default=None, help="Comma-separated sequence ids, e.g. 00,01 [default: all]."),
    click.option(
        "--config",
        "config_file",
        type=click.Path(dir_okay=False),
        default=None,
        help="TOML file: [dataset] name/root/sequences, store, and one table per stage (see sft3d config).",
    ),
    click.option(
        "--set",
        "sets",
        multiple=True,
        metavar="STAGE.PARAM=VALUE",
        help="Override one parameter (repeatable), e.g. --set ground.sensor_height=1.8.",
    ),
]


def _global_options(f):
    """The options every command takes (also accepted before the command name)."""
    for opt in reversed(GLOBAL_OPTIONS):
        f = opt(f)
    return f


class ConfigOption(click.Option):
    """A command's option for one configuration parameter (``config_param``, e.g. ``synth.mode``). It has
    no default of its own: given, it is one more ``--set`` (after the command's ``--set``s, so it wins);
    not given, the configuration decides (stage default → dataset preset → ``--config`` → ``--set``),
    as it does for every other command that reads that parameter."""

    def __init__(self, param_decls, *, config_param: str, **attrs):
        if attrs.get("default") is not None:
            raise TypeError(f"{config_param}: a configuration option has no default of its own")
        help_text = attrs.pop("help", "")
        attrs["help"] = f"{help_text} [default: the configuration's {config_param}]".strip()
        super().__init__(param_decls, default=None, **attrs)
        self.config_param = config_param


def config_option(*param_decls: str, param: str, **attrs):
    """``@click.option`` for configuration parameter ``param`` (see :class:`ConfigOption`)."""
    return click.option(*param_decls, cls=ConfigOption, config_param=param, **attrs)


def _config_sets(ctx: click.Context, kwargs: dict) -> tuple[str, ...]:
    """The ``--set``s of the command's configuration options that were given (taken out of ``kwargs``)."""
    sets = []
    for p in ctx.command.params:
        if isinstance(p, ConfigOption) and p.name is not None:
            value = kwargs.pop(p.name)
            if value is not None:
                sets.append(f"{p.config_param}={value}")
    return tuple(sets)


def with_options(f):
    """Collect the global options of a command into one ``Options`` passed as ``opts`` (command-level
    values over those given before the command name; the command's configuration options as ``--set``s
    after them)."""

    @_global_options
    @click.pass_context
    @functools.wraps(f)
    def wrapper(ctx, store, dataset, root, sequences, config_file, sets, **kwargs):
        on_bad = kwargs.pop("on_bad_scan", "fail")
        own = _config_sets(ctx, kwargs)
        mine = Options(store, dataset, root, sequences, config_file, tuple(sets), on_bad)
        return f(mine.merged(ctx.obj or Options()).with_sets(own), **kwargs)

    return wrapper


def executor_options(f):
    """-j / --executor / --address, passed to the command as ``spec`` (an ExecutorSpec)."""

    @click.option("-j", "--jobs", type=int, default=1, show_default=True, help="Worker processes (or cluster workers).")
    @click.option(
        "--executor",
        type=click.Choice(["serial", "local", "dask", "ray"]),
        default=None,
        help="Where units run [default: serial, or local with -j > 1].",
    )
    @click.option("--address", default=None, help="Dask scheduler or Ray cluster address (default: start a local one).")
    @functools.wraps(f)
    def wrapper(*args, jobs, executor, address, **kwargs):
        from .pipeline import ExecutorSpec

        return f(*args, spec=ExecutorSpec.from_options(executor, jobs, address), **kwargs)

    return wrapper


def bad_scan_option(f):
    return click.option(
        "--on-bad-scan",
        type=click.Choice(["fail", "skip"]),
        default="fail",
        show_default=True,
        help="A bad scan stops the run (fail) or is left out and listed in the manifest (skip).",
    )(f)


def json_option(f):
    return click.option("--json", "as_json", is_flag=True, help="Print JSON instead of tables.")(f)


def _console():
    from rich.console import Console

    return Console()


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
    # past the file size limit a write fails with EFBIG (one line) instead of a silent kill; workers
    # inherit the setting
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)


@main.command()
@click.argument("stage")
@executor_options
@click.option(
    "--shard", default=None, metavar="I/N", help="Run only slice I of N (0-based) of the units, e.g. for a SLURM array."
)
@click.option(
    "--redo-unit",
    "redo",
    multiple=True,
    metavar="UNIT",
    help="Compute this finished unit of STAGE again, e.g. a damaged one named by verify (repeatable).",
)
@bad_scan_option
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
@with_options
def run(opts, stage, spec, shard, redo, quiet):
    """Run STAGE and whatever it needs upstream; finished units are kept, so a rerun resumes.

    STAGE is one of: ground, aggregate, cluster, link, validmap, objects, synth, pretrain, train, infer.

    \b
    Example:
        sft3d run ground --root ../shared/data/semkitti-seq00-0to5 -j 2
        sft3d run link --root data/sim --redo-unit 00
        sft3d run train --root data/sim
    """
    from .app import runs
    from .pipeline.progress import progress_for

    with progress_for(quiet) as progress:
        outcomes = runs.run(opts, stage, spec, shard, progress, tuple(redo))
    for o in outcomes:
        word = {"fresh": "already fresh", "ran": "complete", "partial": "partial"}[o.outcome]
        click.echo(f"{o.stage}: {word}  {o.path}")


@main.command()
@json_option
@with_options
def status(opts, as_json):
    """Show every stage as FRESH, CORRUPT, PARTIAL k/n, STALE (with the cause) or MISSING.

    \b
    Example:
        sft3d status --root ../shared/data/semkitti-seq00-0to5 --set ground.sensor_height=1.8
    """
    from .app import runs

    rows = runs.status(opts)
    if as_json:
        click.echo(json.dumps([r.__dict__ | {"label": r.label()} for r in rows], indent=2))
        return
    from .report.terminal import print_status

    print_status(_console(), rows)


@main.command()
@click.argument("stage", required=False)
@json_option
@click.option(
    "--inputs",
    is_flag=True,
    help="Also hash again every dataset file the units read (whatever its times) and name the stale units.",
)
@with_options
def verify(opts, stage, as_json, inputs):
    """Re-check every file of the current artifacts (of STAGE, or all) against the digests written
    with it; names each damaged unit and the command that recomputes it. Exit code 1 when any (with
    --inputs: also when a unit read a file that changed since).

    \b
    Example:
        sft3d verify link --root data/sim
        sft3d verify --inputs --root data/sim
    """
    from .app import runs

    checks = runs.verify(opts, stage, inputs)
    if as_json:
        click.echo(json.dumps([c.__dict__ | {"redo": c.redo_command()} for c in checks], indent=2, default=vars))
    else:
        from .report.terminal import verify_lines

        for line in verify_lines(checks):
            click.echo(line)
    if any(c.damaged or c.stale for c in checks):
        sys.exit(1)


@main.command()
@click.argument("stage")
@json_option
@click.option("--fp", default=None, help="Fingerprint prefix of the artifact (default: the current configuration's).")
@with_options
def inspect(opts, stage, as_json, fp):
    """Show an artifact: manifest, parameters, arrays, tables, per-unit and per-scan statistics.

    \b
    Example:
        sft3d inspect ground --root ../shared/data/semkitti-seq00-0to5 --json
    """
    from .app import runs

    info = runs.inspect(opts, stage, fp)
    if info.get("note"):
        click.echo(f"note: {info.pop('note')}", err=True)
    if as_json:
        click.echo(json.dumps(info, indent=2, sort_keys=True))
        return
    from .report.terminal import print_inspect

    print_inspect(_console(), info)


@main.command("config")
@json_option
@click.option(
    "--markdown",
    is_flag=True,
    help="Print every stage's parameters (type, default, bounds, meaning) as Markdown, from the code "
    "(docs/guide/parameters.md, `make docs`).",
)
@with_options
def config_(opts, as_json, markdown):
    """Print the resolved configuration (presets, --config file, --set) as TOML for --config.

    Every value is validated first: a bad one is one line naming the key, the value and what is allowed.
    --markdown prints the parameter reference instead: every stage's parameters with their defaults, bounds
    and meanings, and the dataset presets' values, from the code (docs/guide/parameters.md).

    \b
    Example:
        sft3d config --dataset sim --root data/sim --set cluster.min_cluster_size=200 > run.toml
        sft3d run link --config run.toml
        sft3d config --markdown > docs/guide/parameters.md
    """
    if markdown:
        if as_json or opts.sets or opts.config or opts.dataset:
            raise click.UsageError(
                "--markdown documents the code's defaults: it takes no --json, --set, --config or --dataset"
            )
        from .config.reference import parameters_markdown

        click.echo(parameters_markdown(), nl=False)
        return
    from .app.configuration import config_toml, resolved_config

    if as_json:
        click.echo(json.dumps(resolved_config(opts), indent=2))
        return
    click.echo(config_toml(opts), nl=False)


@main.command()
@click.argument("stage")
@with_options
def commit(opts, stage):
    """Complete STAGE once all its units exist (after sharded runs, e.g. a SLURM array).

    \b
    Example:
        sft3d commit ground --root /data/kitti
    """
    from .app import runs

    manifest, path = runs.commit(opts, stage)
    click.echo(f"{stage}: complete ({manifest['n_units']} units)  {path}")


@main.command()
@click.argument("stage")
@click.option(
    "--array-size",
    type=int,
    default=None,
    metavar="N",
    help="Array tasks per stage [default: one per unit where the units are known now].",
)
@click.option("--partition", default=None, help="SLURM partition of every job [default: the cluster's].")
@click.option("--time", "time_limit", default=None, metavar="D-HH:MM:SS", help="Time limit of every job.")
@click.option("--cpus-per-task", type=int, default=1, show_default=True, help="CPUs per task (also its -j).")
@click.option("--mem", default=None, help="Memory per job, e.g. 8G [default: the cluster's].")
@click.option("--out", "out_file", type=click.Path(dir_okay=False), default=None, help="Write the script here.")
@bad_scan_option
@with_options
def slurm(opts, stage, array_size, partition, time_limit, cpus_per_task, mem, out_file):
    """Print a SLURM recipe for STAGE: per stage not yet complete, an sbatch array job of shards
    (`run STAGE --shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT`) and a dependent commit job.

    The script submits the jobs when run with bash; it passes on the global options (store, dataset,
    root, sequences, --config, --set) with absolute paths.

    \b
    Example:
        sft3d slurm link --root /data/kitti --array-size 32 --partition cpu --out link.sh && bash link.sh
    """
    from .app.slurm import Resources, render

    if cpus_per_task < 1:
        raise click.BadParameter(f"must be at least 1, got {cpus_per_task}", param_hint="--cpus-per-task")
    script = render(opts, stage, array_size, Resources(partition, time_limit, cpus_per_task, mem), _sft3d_command())
    if out_file is None:
        click.echo(script, nl=False)
        return
    Path(out_file).write_text(script)
    click.echo(f"wrote {out_file}: submit with `bash {out_file}`", err=True)


def _sft3d_command() -> tuple[str, ...]:
    """How the jobs start this sft3d: the console script that runs now (absolute), else this
    interpreter with the module."""
    argv0 = Path(sys.argv[0])
    if argv0.name == "sft3d" and argv0.is_file():
        return (str(argv0.absolute()),)
    return (sys.executable, "-m", "sft3d.cli")


@main.command()
@click.option("--dry-run", is_flag=True, help="Only list what would be removed.")
@click.option("--drop-baselines", is_flag=True, help="Also remove the baselines' artifacts (kept by default).")
@with_options
def gc(opts, dry_run, drop_baselines):
    """Remove artifacts the current configuration does not use, and abandoned temporary units.

    The baselines of `sft3d compare` on the same data are kept unless --drop-baselines; the working
    folders of the current artifacts (e.g. checkpoints) are always kept.

    \b
    Example:
        sft3d gc --root ../shared/data/semkitti-seq00-0to5 --dry-run
    """
    from .app import runs

    found = runs.gc(opts, dry_run, drop_baselines)
    for item in found:
        verb = "would remove" if dry_run else ("removed" if item.removed else "left (in use or not deletable)")
        click.echo(f"{verb} {item.path}  ({item.size / 1e6:.1f} MB, {item.why})")
    gone = found if dry_run else [i for i in found if i.removed]
    total = sum(i.size for i in gone)
    click.echo(f"{len(gone)} item(s), {total / 1e6:.1f} MB{' (dry run)' if dry_run else ' freed'}")


@main.command()
@click.argument("stage")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Output folder.")
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["seg", "label", "unit"]),
    default="seg",
    show_default=True,
    help="seg: int32 per point; label: SemanticKITTI uint32, value in the high 16 bits; unit (link, synth): "
    "UNIT's OUT/<sequence>/<scan>_<window>.seg, int16 ids per window (synth: OUT is a root, "
    "OUT/sequences/NN and OUT/assets/segments_gridsample/NN).",
)
@click.option(
    "--force",
    is_flag=True,
    help="Write into OUT even when it holds another dataset's export (or, for train, a model; "
    "for --format unit, replace sequence folders holding only an earlier export's files).",
)
@with_options
def export(opts, stage, out_dir, fmt, force):
    """Write STAGE's per-point values as one file per scan: OUT/<sequence>/<scan>.seg (or .label).

    `export train` writes the trained model instead
    (weights.safetensors + config.json). `export link --format unit --out ROOT/assets/segments_gridsample`
    writes the pseudo-labels as valeoai/UNIT's trainer reads them (SemanticKITTI, nuScenes, PandaSet);
    `export synth --format unit --out ROOT2` writes the synthetic sequences as a SemanticKITTI root
    with their training targets in that layout (docs/guide/unit.md).

    \b
    Example:
        sft3d export ground --root ../shared/data/semkitti-seq00-0to5 --out exports/ground
        sft3d export synth --dataset sim --root data/sim --format unit --out data/sim_synthetic
    """
    from .app.export import export as run_export
    from .app.training import MODEL_STAGES, export_trained

    if stage in MODEL_STAGES:
        n, note = export_trained(opts, Path(out_dir), force, stage)
        if note:
            click.echo(f"note: {note}", err=True)
        click.echo(f"{stage}: wrote the model ({n} files) to {out_dir}  (sft3d infer --model {out_dir})")
        return
    res = run_export(opts, stage, Path(out_dir), fmt, force)
    if res.note:
        click.echo(f"note: {res.note}", err=True)
    ext = "seg" if fmt == "unit" else fmt
    click.echo(
        f"{stage}: wrote {res.files} .{ext} files under {out_dir}" + (" (UNIT's layout)" if fmt == "unit" else "")
    )
    if res.trees:
        click.echo(f"{stage}: wrote {res.trees} scans as a SemanticKITTI tree under {Path(out_dir) / 'sequences'}")
        if fmt == "unit":
            click.echo(f"  for UNIT's trainer: data.train_dataset.data_dir={Path(out_dir).resolve()}")


@main.command()
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default="exports/link",
    show_default=True,
    help="Where the pseudo-labels are exported (OUT/<sequence>/<scan>.seg).",
)
@click.option("--format", "fmt", type=click.Choice(["seg", "label"]), default="seg", show_default=True)
@click.option("--force", is_flag=True, help="Write into OUT even when it holds another dataset's export.")
@executor_options
@bad_scan_option
@json_option
@with_options
def pseudolabels(opts, out_dir, fmt, force, spec, as_json):
    """Run ground → aggregate → cluster → link, export the pseudo-labels and summarise the run.

    \b
    Example:
        sft3d pseudolabels --dataset sim --root data/sim -j 2 --out exports/link
    """
    from .app.pseudolabels import pseudolabels as run_pseudolabels
    from .pipeline.progress import progress_for

    with progress_for(as_json) as progress:
        summary = run_pseudolabels(opts, Path(out_dir), fmt, spec, progress, force)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    from .report.terminal import print_pseudolabel_summary

    print_pseudolabel_summary(_console(), summary)


@main.command()
@config_option(
    "--mode",
    param="synth.mode",
    type=click.Choice(["paper", "scene"]),
    help="paper: base ground + objects at their recorded place (SFT3D's PCSS); scene: whole base scene, "
    "objects on random valid cells with random yaw and scale (sft3d's extension).",
)
@config_option(
    "--n-objects",
    param="synth.n_objects",
    type=int,
    help="paper mode: at most this many objects per scan (N_s); scene mode: objects tried per sequence.",
)
@config_option("--n-sequences", param="synth.n_sequences", type=int, help="Synthetic sequences to build.")
@config_option("--length", param="synth.length", type=int, help="Scans per synthetic sequence.")
@config_option("--seed", param="synth.seed", type=int, help="Same seed, same sequences.")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Also export the synthetic sequences there (as `sft3d export synth --out DIR` does).",
)
@executor_options
@json_option
@with_options
def synth(opts, out_dir, spec, as_json):
    """Build synthetic sequences: database objects pasted collision-free into base windows.

    Without options they are the configuration's (synth.*: the ones `sft3d train` trains on, scene mode
    by default); each option, like --set synth.PARAM=VALUE, changes one parameter. --sequences picks
    the base dataset's sequences, as for every command.

    \b
    Example:
        sft3d synth --root data/sim
        sft3d synth --n-objects 600 --n-sequences 2 --length 40 --seed 0 --root data/sim
        sft3d synth --mode paper --n-objects 600 --root data/sim
    """
    from .app.synth import synth as run_synth
    from .pipeline.progress import progress_for

    with progress_for(as_json) as progress:
        summary = run_synth(opts, spec, progress, out_dir)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    from .report.terminal import synth_summary_lines

    for line in synth_summary_lines(summary):
        click.echo(line)


@main.command()
@click.option(
    "--methods",
    default="4D-Seg,4D-Seg++,TARL-Seg,TARL-Seg++,3DUIS++,sft3d",
    show_default=True,
    help="Comma-separated baselines to run and score (each with its published rule; sft3d: this tool's "
    "default pseudo-labels; 3DUIS++: a row saying why it is not reproduced).",
)
@executor_options
@json_option
@with_options
def compare(opts, methods, spec, as_json):
    """Run the paper's baselines on the dataset and print one table like the paper's Table I.

    Also writes <store>/eval/compare.md and compare.parquet.

    \b
    Example:
        sft3d compare --dataset sim --root data/sim -j 2 --methods 4D-Seg,4D-Seg++
    """
    from .app.compare import compare as run_compare
    from .eval.baselines import rows_to_markdown
    from .pipeline.progress import progress_for

    names = [m.strip() for m in methods.split(",") if m.strip()]
    with progress_for(as_json) as progress:
        rows, md, pq_path = run_compare(opts, names, spec, progress)
    if as_json:
        click.echo(
            json.dumps(
                [
                    {"method": r.method, "online": r.online, **r.scores, "seconds": r.seconds, "note": r.note}
                    for r in rows
                ],
                indent=2,
            )
        )
        return
    click.echo(rows_to_markdown(rows), nl=False)
    click.echo(f"written: {md} and {pq_path}", err=True)


@main.command()
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Dataset root to write [--split: its folder].",
)
@click.option(
    "--split",
    type=click.Choice(["training", "development", "test", "kitti00"]),
    default=None,
    help="A declared split (sft3d/sim/splits.py): its seed, sequences, scans and folder (kitti00: one "
    "4,541-scan sequence along SemanticKITTI 00's trajectory in ../shared/data); nothing is written when "
    "the folder already holds it.",
)
@click.option(
    "--n-sequences", "n_sequences", type=int, default=1, show_default=True, help="Number of sequences (00, 01, …)."
)
@click.option("--scans", "n_scans", type=int, default=120, show_default=True, help="Scans per sequence (10 Hz).")
@click.option("--seed", type=int, default=0, show_default=True, help="Same seed, same bytes.")
@click.option(
    "--trajectory",
    type=click.Path(dir_okay=False, exists=True),
    default=None,
    help="Drive along a KITTI poses.txt (camera frame) instead of a generated street.",
)
@click.option(
    "--calib",
    type=click.Path(dir_okay=False, exists=True),
    default=None,
    help="calib.txt with the Tr of --trajectory [default: KITTI's axis convention].",
)
@click.option("--start", type=int, default=0, show_default=True, help="First row of --trajectory to use.")
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["semantickitti", "nuscenes", "pandaset"]),
    default="semantickitti",
    show_default=True,
    help="Layout and sensor: SemanticKITTI (HDL-64E, 10 Hz), nuScenes v1.0-mini (HDL-32E, 20 Hz sweeps, "
    "panoptic labels every 10th), PandaSet (Pandar64 + a forward sensor, 10 Hz, cuboids).",
)
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
@click.option(
    "--force", is_flag=True, help="Write into a folder that already holds a dataset (its scans are replaced)."
)
def simulate(out_dir, split, n_sequences, n_scans, seed, trajectory, calib, start, fmt, quiet, force):
    """Write simulated LiDAR sequences with exact labels in a dataset's layout.

    Takes no pipeline options: it writes a dataset, not an artifact. --scans counts the
    sweeps (nuScenes) or frames (PandaSet) of each sequence. --split writes one of the declared
    kinds: training (what pseudo-labels and training read), development (where every choice is
    made) and test (which only scores finished recipes), and kitti00 (SemanticKITTI 00's length
    and trajectory, for measuring); see `sft3d/sim/splits.py`.

    \b
    Example:
        sft3d simulate --split development
        sft3d simulate --split kitti00
        sft3d simulate --out data/sim --n-sequences 2 --scans 120 --seed 0
        sft3d simulate --out data/sim_nuscenes --format nuscenes --scans 200
    """
    from .app.simulate import check_out, sequences_present, split_settings
    from .app.simulate import simulate as run_simulate

    first = 0
    if split is not None:
        if trajectory or calib or start or fmt != "semantickitti":
            raise click.UsageError(
                "--split writes its own sequences in the SemanticKITTI layout: no --trajectory, --calib, --start "
                "or --format"
            )
        out, declared = split_settings(split, out_dir)
        trajectory, calib = declared.trajectory, declared.calib
        first = sequences_present(out, declared)
        if first == declared.n_sequences:
            click.echo(f"{out}: already holds the {split} split (seed {declared.seed}); nothing to write")
            return
        if first:
            click.echo(
                f"{out}: holds the first {first} of the {split} split's {declared.n_sequences} sequences: adding the rest"
            )
        out_dir, seed, n_sequences, n_scans = str(out), declared.seed, declared.n_sequences, declared.n_scans
    elif out_dir is None:
        raise click.UsageError("give --out DIR (or --split NAME)")
    else:
        note = check_out(Path(out_dir), force)
        if note:
            click.echo(note, err=True)

    def progress(done, total, seq_id):
        if not quiet and (done % 20 == 0 or done == total):
            click.echo(f"simulate: {done}/{total} scans (sequence {seq_id})", err=True)

    ids = run_simulate(
        Path(out_dir), n_sequences, n_scans, seed, trajectory, calib, start, progress, fmt, split, first=first
    )
    where = {"semantickitti": Path(out_dir) / "sequences", "nuscenes": Path(out_dir) / "v1.0-mini"}.get(fmt, out_dir)
    click.echo(f"wrote {len(ids) - first} sequence(s) × {n_scans} scans under {where} ({fmt} layout)")


@main.command()
@click.argument("stage")
@click.option("--sequence", default=None, help="Sequence to show [default: the first].")
@click.option(
    "--scan", "scans", default="0", show_default=True, help="Scan index, or a slice like 0:40:5 for a series."
)
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="PNG (a grid for a series) or .gif (animated) to write.",
)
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
    from .app.view import view as run_view

    for line in run_view(
        opts, stage, sequence, scans, out_path, beside_gt, show_validmap, show_boxes, extent, rrd, show
    ):
        click.echo(line)


@main.command()
@config_option(
    "--preset",
    param="train.preset",
    type=click.Choice(["tiny", "paper"]),
    help="Model size: tiny (CPU, 0.3 m voxels) or paper (GPU, 0.15 m).",
)
@config_option(
    "--steps", param="train.steps", type=click.IntRange(min=1), help="Optimisation steps over both stages, at least 1."
)
@config_option("--device", param="train.device", help="cpu or cuda.")
@executor_options
@json_option
@with_options
def train(opts, spec, as_json):
    """Train the online segmenter on the pseudo-labels (and synthetic sequences), resumably.

    Runs whatever is missing upstream (ground … link, validmap, objects, synth) first, with -j workers;
    training itself runs in this process. A killed or interrupted run continues from its last
    checkpoint when the same command is run again.

    \b
    Example:
        sft3d train --dataset sim --root data/sim --preset tiny --steps 1000
    """
    from .app.training import train as run_train
    from .pipeline.progress import progress_for

    with progress_for(as_json) as progress:
        summary = run_train(opts, progress, spec)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    stages = "; ".join(
        f"stage {k} ({v['steps']} steps) loss {v['first_loss']:.4f} → {v['final_loss']:.4f}"
        for k, v in summary["loss_by_stage"].items()
    )
    click.echo(f"train: {summary['steps']} steps, {summary['parameters'] / 1e6:.2f} M parameters; {stages}")
    click.echo(f"train: model in {summary['model']}  (sft3d export train --out DIR copies it)")


@main.command()
@click.option(
    "--model",
    "model_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="A model folder from `sft3d export train` [default: this store's trained model].",
)
@config_option("--device", param="infer.device", help="cpu or cuda.")
@executor_options
@json_option
@with_options
def infer(opts, model_dir, spec, as_json):
    """Run a trained model online over every sequence (scan t sees only scans up to t) and score it.

    Writes labels in the schema of `link`, so eval, export, view and compare read them the same way.

    \b
    Example:
        sft3d infer --dataset sim --root data/sim_test --model models/tiny
    """
    from .app.training import infer as run_infer
    from .pipeline.progress import progress_for

    model = str(Path(model_dir).resolve()) if model_dir else None
    sets = (f"infer.model={model}",) if model else ()
    with progress_for(as_json) as progress:
        res = run_infer(opts.with_sets(sets), progress, spec)
    if res.note:
        click.echo(f"note: {res.note}", err=True)
    if as_json:
        click.echo(json.dumps(res.summary, indent=2))
        return
    s = res.summary
    click.echo(f"infer: {s['n_scans']} scans, {s['n_ids']} instance ids  {s['artifact']}")
    if res.eval is not None:
        from .report.terminal import print_eval

        print_eval(_console(), res.eval)


@main.command("eval")
@click.option("--pred-stage", default=None, help="Score a pipeline stage's per-point output (current configuration).")
@click.option(
    "--pred",
    "--pred-dir",
    "pred_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Score a folder of predictions: sft3d's exports (DIR/<sequence>/<scan>.seg or .label), UNIT's "
    "predictions (ROOT/assets/<experiment>) or UNIT's int16 segments (ROOT/assets/segments_gridsample).",
)
@click.option(
    "--pred-format",
    type=click.Choice(["auto", "sft3d", "unit-pred", "unit-segments"]),
    default="auto",
    show_default=True,
    help="The folder's layout; auto tells it from the file names (and refuses a folder where two fit): "
    "unit-pred: int32 ids per sequence; unit-segments: <scan>_<w>.seg, int16 ids per window (offset per w).",
)
@click.option(
    "--against",
    "against_stage",
    default=None,
    help="Also score this stage on the same scans and print the ratio (e.g. link: the pseudo-labels).",
)
@click.option(
    "--against-dir", type=click.Path(file_okay=False), default=None, help="The same, for a folder of exports."
)
@click.option(
    "--oracle-ids",
    is_flag=True,
    help="Score the predicted segments with the ids of perfect association (each the ground-truth "
    "instance it overlaps most): what a tracker could at best make of them. With --against: the "
    "prediction's score as predicted is the reference.",
)
@json_option
@with_options
def eval_(opts, pred_stage, pred_dir, pred_format, against_stage, against_dir, oracle_ids, as_json):
    """Score instance labels against ground truth: S_assoc^temp, IoU*, S_assoc, unfiltered and filtered.

    With --against, a second labeling of the same scans is scored by the same rules and each score
    is printed beside it with the ratio: the online model against the pseudo-labels it learned from.
    --pred-dir also reads valeoai/UNIT's layouts: its predictions and its int16 segments, whose
    window-local ids count as distinct per window (docs/guide/unit.md).

    \b
    Example:
        sft3d eval --root ../shared/data/semkitti-seq00-0to5 --pred exports/link
        sft3d eval --root ROOT --sequences 08 --pred-dir ROOT/assets/sk_temporal
        sft3d eval --dataset nuscenes --root ROOT --pred-dir ROOT/assets/segments_gridsample
        sft3d eval --dataset sim --root data/sim_dev --pred-stage infer --against link
        sft3d eval --dataset sim --root data/sim_dev --pred-stage infer --oracle-ids
    """
    from .app.evaluation import compare_cmd, evaluate_cmd, oracle_cmd

    if oracle_ids and (against_stage is not None or against_dir is not None):
        raise click.UsageError("--oracle-ids compares a prediction with itself: no --against")
    if oracle_ids:
        comparison = oracle_cmd(opts, pred_stage, pred_dir, pred_format)
        if as_json:
            click.echo(json.dumps(comparison.summary(), indent=2))
            return
        from .report.terminal import print_comparison

        print_comparison(_console(), comparison)
        return
    if against_stage is not None or against_dir is not None:
        comparison = compare_cmd(opts, pred_stage, pred_dir, against_stage, against_dir, pred_format)
        for res in (comparison.pred, comparison.ref):
            if res.note:
                click.echo(f"note: {res.note}", err=True)
        if as_json:
            click.echo(json.dumps(comparison.summary(), indent=2))
            return
        from .report.terminal import print_comparison

        print_comparison(_console(), comparison)
        return
    result = evaluate_cmd(opts, pred_stage, pred_dir, pred_format=pred_format)
    if result.note:
        click.echo(f"note: {result.note}", err=True)
    if as_json:
        click.echo(json.dumps(result.summary(), indent=2))
        return
    from .report.terminal import print_eval

    print_eval(_console(), result)


@main.command()
@click.argument("name", required=False)
@click.option("--list", "list_only", is_flag=True, help="List the shipped experiments and their variants.")
@click.option(
    "--budget",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Minutes for all training runs (a finite number > 0); sets train.steps.",
)
@click.option(
    "--steps", type=click.IntRange(min=1), default=None, help="Training steps of every run (instead of --budget)."
)
@click.option("--seeds", type=int, default=3, show_default=True, help="Seeds per trained variant (0, 1, …).")
@click.option("--train-root", default=None, help="Training data [default: --root, else data/sim].")
@click.option("--test-root", default=None, help="Held-out simulated data [default: data/sim_test].")
@click.option(
    "--real-root",
    default="../shared/data/semkitti-seq00-0to5",
    show_default=True,
    help="Real SemanticKITTI scans, a second test set (skipped with a note when absent).",
)
@click.option("--no-real", is_flag=True, help="No real test set.")
@click.option(
    "--out",
    "out_dir",
    default=None,
    help="Where the tables go, in OUT/paper/NAME/ (shipped) or OUT/dev/NAME/ [default: STORE/experiments; "
    "make paper-tables: docs/results].",
)
@click.option("--note", default="", help="A line about the data for the tables (e.g. the simulation seeds).")
@click.option(
    "--from-runs",
    "from_runs",
    default=None,
    metavar="RECORD",
    help="Remake NAME's tables from its runs record (NAME.runs.parquet) alone, nothing run: for a table "
    "whose store is gone.",
)
@click.option("--dry-run", is_flag=True, help="Only show the plan: steps per run, runs complete and to run.")
@executor_options
@json_option
@with_options
def experiment(
    opts,
    name,
    list_only,
    budget,
    steps,
    seeds,
    train_root,
    test_root,
    real_root,
    no_real,
    out_dir,
    note,
    from_runs,
    dry_run,
    spec,
    as_json,
):
    """Run one of the paper's experiments (or `all`): each variant × seed is train → infer → eval.

    NAME is a shipped experiment (see --list), `all`, or a path to an experiment TOML file. Every
    step is a stage of the store: a killed experiment resumes and finished variants are reused.
    Writes OUT/paper/NAME/ (a shipped experiment; else OUT/dev/NAME/): NAME.md, NAME.parquet (mean ± std
    over seeds), NAME.runs.parquet and NAME.claims.parquet.

    \b
    Example:
        sft3d experiment --list
        sft3d experiment components --budget 30 --seeds 3 --train-root data/sim --test-root data/sim_test
        sft3d experiment components --from-runs docs/results/paper/components/components.runs.parquet --out /tmp/t
    """
    from .app import experiment as exp

    if list_only:
        items = exp.list_experiments()
        if as_json:
            click.echo(json.dumps(items, indent=2))
            return
        for it in items:
            click.echo(f"{it['name']:<12} {it['title']}  [{', '.join(it['variants'])}]")
        return
    if not name:
        raise click.UsageError("give an experiment NAME (or `all`), or --list")
    if budget is not None and not math.isfinite(budget):
        raise click.BadParameter(f"{budget}: give a finite number of minutes", param_hint="--budget")
    settings = exp.Settings(
        budget=budget,
        steps=steps,
        seeds=seeds,
        train_root=train_root,
        test_root=test_root,
        real_root=None if no_real else real_root,
        out=out_dir,
        note=note,
        from_runs=from_runs,
    )
    settings.command = exp.command_line(opts, name, settings)
    if dry_run:
        for line in exp.dry_run(opts, [name], settings):
            click.echo(line)
        return
    from .pipeline.progress import progress_for

    with progress_for(as_json) as progress:
        _, outcomes = exp.run_experiments(opts, [name], settings, spec, progress, lambda t: click.echo(t, err=True))
    if as_json:
        click.echo(json.dumps({o.experiment.name: o.tables.summary_rows for o in outcomes}, indent=2, default=str))
        return
    for o in outcomes:
        click.echo(o.tables.markdown.read_text())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
