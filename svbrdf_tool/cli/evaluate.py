"""``svbrdf-tool evaluate-training``: the paper's MoE / LDAE / PCA comparison at small scale."""

from __future__ import annotations

import click


def _counts(ctx, param, value):
    try:
        counts = tuple(int(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter("a comma-separated list of integers, e.g. 4,8,12,16")
    if not counts or min(counts) < 2 or any(k % 2 for k in counts):
        raise click.BadParameter("pattern counts must be even integers >= 2 (PCA splits +/- pairs)")
    return counts


@click.command("evaluate-training")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for the runs and results.json (must be empty or new).")
@click.option("--doc", "doc_path", type=click.Path(dir_okay=False), default=None,
              help="Also write this Markdown page (e.g. docs/evaluation.md) and its plot beside it.")
@click.option("--config", default="eval-mini", show_default=True, help="Base training config (preset or JSON).")
@click.option("--patterns", "pattern_counts", default="4,8,12,16", show_default=True, callback=_counts,
              help="Pattern counts # to compare.")
@click.option("--experts", "n_experts", default=8, show_default=True, type=int, help="n of the MoE (power of 2).")
@click.option("--main-steps", type=click.IntRange(min=1), default=None, help="Override the config's main steps.")
@click.option("--ae-steps", type=click.IntRange(min=1), default=None, help="Override the config's AE steps.")
@click.option("--ablation-patterns", type=int, default=8, show_default=True,
              help="# at which the top-k and position ablations run (0: skip them).")
@click.option("--max-minutes", type=click.FloatRange(min=0.1), default=30.0, show_default=True,
              help="Wall-clock budget; runs not started by then are reported as not run.")
@click.option("--seed", type=int, default=None, help="Override the base config's seed (replicates).")
def command(out_dir, doc_path, config, pattern_counts, n_experts, main_steps, ae_steps, ablation_patterns,
            max_minutes, seed):
    """Train MoE, MoE/2, LDAE, LDAE(2x) and PCA at each # on the small device and compare validation losses."""
    try:
        from ..training.evaluation import run_evaluation
    except ImportError as e:
        raise click.ClickException(f"evaluation needs torch (pip install 'svbrdf-tool[train]'): {e}")
    summary = run_evaluation(out_dir, doc_path, config, pattern_counts, n_experts, main_steps, ae_steps,
                             ablation_patterns or None, max_minutes, log=lambda m: click.echo(m, err=True),
                             seed=seed)
    for r in summary["results"]:
        v = f"{r['val_loss']:.4g}" if r["status"] == "ok" else r["status"]
        click.echo(f"# = {r['n_patterns']:2d}  {r['method']:<13} {v}")
