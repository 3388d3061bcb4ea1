"""``svbrdf-tool train``: train the capture network (latent AE, then gating + decoders + patterns)."""

from __future__ import annotations

import os
import shlex

import click


@click.command("train")
@click.option("--config", "config", required=True,
              help="A preset (paper, default, tiny) or a config JSON path.")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=str),
              help="Run directory (created; must be empty unless --resume). Must not be, contain or lie inside "
                   "--ae-from or the config file, nor hold scan.json, device.json or a model's card.json "
                   "(docs/production.md).")
@click.option("--device", "torch_device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True,
              help="Where torch trains.")
@click.option("--resume", is_flag=True,
              help="Continue the training run in --out from its latest checkpoint (a new or empty --out starts "
                   "it; a folder with files that is no training run is refused).")
@click.option("--max-minutes", type=click.FloatRange(min=0.01), default=None,
              help="Wall-clock budget of the whole run (overrides the config's max_minutes).")
@click.option("--seed", type=int, default=None, help="Override the config's seed.")
@click.option("--threads", type=click.IntRange(min=1), default=None, help="Override the config's torch threads.")
@click.option("--phase", "phases", type=click.Choice(["all", "ae"]), default="all", show_default=True,
              help="ae: train only the latent autoencoder (reuse it later with --ae-from).")
@click.option("--ae-from", type=click.Path(file_okay=False, exists=True), default=None,
              help="Reuse the finished AE of this run directory (same device, data, AE phase and widths).")
@click.option("--init-from", type=click.Path(file_okay=False, exists=True), default=None,
              help="Warm start from the finished network of this run (with --phase ae its AE, else its main "
                   "network: patterns, gating, decoders), with a fresh schedule; the distillation-only steps "
                   "are skipped.")
@click.option("--freeze-encoder", is_flag=True,
              help="With --phase ae and --init-from: train only the latent transform, keeping the latent space, "
                   "so a network distilled against that AE can take the new transform (--init-from it).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def command(config, out_dir, torch_device, resume, max_minutes, seed, threads, phases, ae_from, init_from,
            freeze_encoder, quiet):
    """Train a network for a device and write a run directory (see docs/training.md)."""
    from ..errors import OutputError
    from ..safety import check_not_protected, check_output, format_of

    # --out is written into: never the --ae-from run or the config file, nor a scan, model or device folder
    check_output(out_dir, [("AE run (--ae-from)", ae_from), ("run (--init-from)", init_from),
                           ("config file", config if os.path.isfile(config) else None)])
    if os.path.lexists(out_dir) and not os.path.isdir(out_dir):
        raise OutputError("exists and is not a folder; the run directory must be a folder", out_dir)
    if os.path.isdir(out_dir):
        run_card = format_of(os.path.join(out_dir, "card.json")) == "svbrdf-tool/training-card"
        check_not_protected(out_dir, allowed=("card.json",) if run_card else ())
    try:
        from ..training.config import load_config
        from ..training.trainer import train
    except ImportError as e:  # torch is the `train` extra
        raise click.ClickException(f"training needs torch (pip install 'svbrdf-tool[train]'): {e}")

    cfg = load_config(config)
    if seed is not None:
        cfg = cfg.with_overrides(seed=seed)
    if threads is not None:
        cfg = cfg.with_overrides(threads=threads)
    if phases == "ae" and ae_from is not None:
        raise click.UsageError("--phase ae trains an AE: it cannot take --ae-from")
    if freeze_encoder and (phases != "ae" or init_from is None):
        raise click.UsageError("--freeze-encoder continues a trained AE: it needs --phase ae and --init-from")
    parts = ["svbrdf-tool", "train", "--config", config, "--out", out_dir, "--device", torch_device]
    parts += ["--resume"] if resume else []
    parts += ["--max-minutes", f"{max_minutes:g}"] if max_minutes is not None else []
    parts += ["--seed", str(seed)] if seed is not None else []
    parts += ["--threads", str(threads)] if threads is not None else []
    parts += ["--phase", phases] if phases != "all" else []
    parts += ["--ae-from", ae_from] if ae_from is not None else []
    parts += ["--init-from", init_from] if init_from is not None else []
    parts += ["--freeze-encoder"] if freeze_encoder else []
    cmd = " ".join(shlex.quote(str(a)) for a in parts)
    card = train(cfg, out_dir, torch_device=torch_device, resume=resume, max_minutes=max_minutes, command=cmd,
                 progress=not quiet, ae_from=ae_from, phases=phases, init_from=init_from,
                 freeze_encoder=freeze_encoder)
    if phases == "ae":
        v = card["phases"]["ae"]["validation"]
        click.echo(f"wrote {out_dir}: {card['phases']['ae']['steps']} AE steps, validation loss {v['val_loss']:.4g}")
        return
    v = card["validation"]["main"]
    click.echo(f"wrote {out_dir}: {card['steps']['ae']} AE + {card['steps']['main']} main steps, "
               f"validation loss {v['val_loss']:.4g} (top-1), patterns sha256 {card['patterns_sha256'][:12]}")
