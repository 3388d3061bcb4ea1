"""A/B of trainer settings at equal wall-clock time: one variant per call, prints its validation loss.

Variants are ``+``-joined overrides of ``configs/default.json`` (with 5 % noise and constant
lr 1e-3 as the common base, so that every variant differs only by what it names):

    ae:   old | sparse | param | param+sparse | rank<R> (per-panel low-rank specular head)
          | lh<W1>-<W2>... (latent-transform hidden widths)
    main: old | pos | distill[N] | lw<W> | sparse<M> | bal<B> | cos | b<BATCH> | lr<LR>
          | dw<W> (every decoder hidden layer W wide, the depth kept)

    python benchmarks/bench_training.py ae old --minutes 1.5 --out runs/ab
    python benchmarks/bench_training.py main pos+distill900+lw1 --minutes 4 --ae runs/ab/ae-old --threads 1

``main`` reuses the finished AE of ``--ae`` (a run directory written by an ``ae`` call).
The figures of docs/training.md ("Sample efficiency") were measured with these calls.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def base_config(minutes: float, phase: str) -> dict:
    d = json.loads((ROOT / "svbrdf_tool" / "training" / "configs" / "default.json").read_text())
    d["data"]["noise"] = 0.05
    d["val_every"] = 10**9
    d["arch"]["use_position"] = False
    d["loss"].update(mode="topk", top_k=2, sparse_leds=0, latent_weight=0.0, distill_steps=0, balance=0.0)
    for ph in ("ae", "main"):
        d[ph].update(steps=10**6, lr=1e-3, warmup_steps=0, schedule="constant")
    d["main"]["batch"] = 128
    d[phase]["max_minutes"] = minutes
    # the run's budget covers both phases' (a shorter one would scale this phase's down)
    d["max_minutes"] = d["ae"]["max_minutes"] + d["main"]["max_minutes"] + 5
    return d


def apply(d: dict, phase: str, variant: str) -> dict:
    for v in variant.split("+"):
        if v == "old":
            continue
        if phase == "ae" and v == "sparse":
            d["loss"].update(sparse_leds=1024, lobe_leds=8)
        elif phase == "ae" and v == "param":
            d["arch"].update(encoder_input="parameters", encoder_hidden=[256, 256])
        elif v.startswith("lh"):
            d["arch"]["latent_hidden"] = [int(x) for x in v[2:].split("-")]
        elif phase == "main" and v.startswith("dw"):
            d["arch"]["decoder_hidden"] = [int(v[2:])] * len(d["arch"]["decoder_hidden"])
        elif v.startswith("rank"):
            d["arch"]["specular_rank"] = int(v[4:])
        elif v == "pos":
            d["arch"]["use_position"] = True
        elif v.startswith("distill"):
            d["loss"]["distill_steps"] = int(v[7:] or 10**9)
        elif v.startswith("lw"):
            d["loss"]["latent_weight"] = float(v[2:])
        elif v.startswith("sparse"):
            d["loss"]["sparse_leds"] = int(v[6:])
        elif v.startswith("bal"):
            d["loss"]["balance"] = float(v[3:])
        elif v == "cos":
            d[phase].update(schedule="cosine", warmup_steps=100)
        elif v.startswith("b") and v[1:].isdigit():
            d[phase]["batch"] = int(v[1:])
        elif v.startswith("lr"):
            d[phase]["lr"] = float(v[2:])
        else:
            raise SystemExit(f"unknown {phase} variant part {v!r}")
    return d


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("phase", choices=["ae", "main"])
    ap.add_argument("variant")
    ap.add_argument("--minutes", type=float, default=4.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ae", default=None, help="run directory of a finished AE (main)")
    ap.add_argument("--out", default="runs/ab")
    args = ap.parse_args(argv)

    import torch

    from svbrdf_tool.training.checkpoint import load_checkpoint
    from svbrdf_tool.training.config import config_from_dict
    from svbrdf_tool.training.trainer import Trainer

    d = apply(base_config(args.minutes, args.phase), args.phase, args.variant)
    d["threads"] = args.threads
    if args.phase == "main":
        if not args.ae:
            raise SystemExit("main needs --ae RUN (a finished AE run of this script)")
        d["ae"] = json.loads((Path(args.ae) / "config.json").read_text())["config"]["ae"]
    cfg = config_from_dict(d)
    out = Path(args.out) / f"{args.phase}-{args.variant}"
    shutil.rmtree(out, ignore_errors=True)
    state = load_checkpoint(Path(args.ae) / "checkpoints" / "ae.pt")[0]["model"] if args.phase == "main" else None
    t = Trainer(cfg, out, progress=False, ae_state=state, log=lambda m: None)
    t.prepare()
    t0 = time.perf_counter()
    ae, info = t.train_ae()
    if args.phase == "ae":
        v = info["validation"]
        print(f"ae {args.variant:24s} steps {info['steps']:6d} ({info['steps_per_s']:.2f}/s) val {v['val_loss']:.4f} "
              f"d {v['val_d']:.4f} s {v['val_s']:.2f} ({time.perf_counter() - t0:.0f} s)")
        return
    model, info = t.train_main(ae)
    model.eval()
    with torch.no_grad():
        picks = [model.gate(model.normalise(model.patterns(b.full), b.position_mm if model.arch.use_position else None))
                 .argmax(1) for _, b in t.val.chunks(256)]
    counts = torch.bincount(torch.cat(picks), minlength=cfg.n_experts)
    share = counts.float() / counts.sum()
    v = info["validation"]
    print(f"main {args.variant:28s} steps {info['steps']:6d} ({info['steps_per_s']:.2f}/s) val {v['val_loss']:.4f} "
          f"d {v['val_d']:.4f} s {v['val_s']:.2f} experts>=2% {int((share >= 0.02).sum())} "
          f"largest {100 * float(share.max()):.0f}% counts {counts.tolist()}")


if __name__ == "__main__":
    main()
