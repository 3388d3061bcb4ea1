"""The paper's comparison at small scale (docs/evaluation.md): MoE vs LDAE vs LDAE(2x) vs PCA vs MoE/2.

On ``lightstage-mini``, one latent autoencoder is pre-trained and shared; then for each
pattern count # in ``pattern_counts`` these main networks train for the same number of
steps on the same data stream and are scored on the same fixed validation set:

``moe``        gated MoE, n experts, learned patterns
``moe_half``   the same with n / 2 experts
``ldae``       one decoder (n = 1, no gating), learned patterns
``ldae_2x``    one decoder with about twice the parameters (hidden widths x sqrt 2)
``pca``        one decoder on fixed PCA patterns (signed components split into +/- rows)
``moe_pcainit``, ``ldae_pcainit``  MoE / LDAE whose learned patterns start from the PCA ones

and, at one # (``ablation_patterns``), two ablations of ``moe``: the top-k loss instead of
the exact loss, and the texel position as an extra input.  The score is the top-1 routed
validation loss (Eq. 3, what inference does).  Results go to ``results.json`` and
``results.csv`` in the output folder, and to a Markdown page with a plot.

Runs execute in a fixed order (by #); a wall-clock budget ends the sweep early, and the
runs that did not happen are listed as such -- never filled in.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import torch

from ..device import load_device
from ..errors import InputError
from .checkpoint import load_checkpoint, write_json_atomic
from .config import TrainConfig, load_config
from .data import Sampler, ValidationSet
from .trainer import Trainer, tune_process

METHODS = ("moe", "moe_half", "ldae", "ldae_2x", "pca", "moe_pcainit", "ldae_pcainit")
ABLATIONS = ("moe_topk", "moe_position")
LABELS = {
    "moe": "MoE (n experts)",
    "moe_half": "MoE, n/2 experts",
    "ldae": "LDAE",
    "ldae_2x": "LDAE (2x)",
    "pca": "PCA patterns",
    "moe_pcainit": "MoE, learned from PCA init",
    "ldae_pcainit": "LDAE, learned from PCA init",
    "moe_topk": "MoE, top-k loss",
    "moe_position": "MoE + position input",
}


def method_config(base: TrainConfig, method: str, n_patterns: int, n_experts: int) -> TrainConfig:
    """The TrainConfig of one method at one pattern count."""
    arch = dict(base.arch)
    kw = dict(n_patterns=n_patterns, n_experts=n_experts, patterns="learned", name=f"{method}-{n_patterns}")
    if method == "moe_half":
        kw["n_experts"] = max(1, n_experts // 2)
    elif method in ("ldae", "pca", "ldae_pcainit"):
        kw["n_experts"] = 1
    elif method == "ldae_2x":
        kw["n_experts"] = 1
        arch["decoder_hidden"] = [int(round(w * math.sqrt(2))) for w in arch["decoder_hidden"]]
    if method == "pca":
        kw["patterns"] = "pca"
    if method in ("moe_pcainit", "ldae_pcainit"):
        kw["pattern_init"] = "pca"
    loss = base.loss
    if method == "moe_topk":
        loss = dataclasses.replace(loss, mode="topk")
    if method == "moe_position":
        arch["use_position"] = True
    return dataclasses.replace(base, arch=arch, loss=loss, **kw)


def _decoder_params(cfg: TrainConfig) -> int:
    a = cfg.arch
    n_in = cfg.n_patterns + (3 if a.get("use_position") else 0)
    dims = [n_in, *a["decoder_hidden"], a["latent_dim"]]
    dec = sum(i * o + o for i, o in zip(dims[:-1], dims[1:]))
    bits = int(round(math.log2(cfg.n_experts)))
    gd = [n_in, *a["gating_hidden"], 1]
    gate = sum(i * o + o for i, o in zip(gd[:-1], gd[1:]))
    return cfg.n_experts * dec + bits * gate


def run_evaluation(out_dir, doc_path=None, config: str = "eval-mini", pattern_counts=(4, 8, 12, 16),
                   n_experts: int = 8, main_steps: int | None = None, ae_steps: int | None = None,
                   ablation_patterns: int | None = 8, max_minutes: float = 30.0, progress: bool = False,
                   log=print, seed: int | None = None) -> dict:
    """Train and score every method; write results (and ``doc_path`` + its plot if given)."""
    t0 = time.perf_counter()
    base = load_config(config)
    if seed is not None:
        base = dataclasses.replace(base, seed=int(seed))
    if main_steps is not None:
        base = dataclasses.replace(base, main=dataclasses.replace(base.main, steps=int(main_steps)))
    if ae_steps is not None:
        base = dataclasses.replace(base, ae=dataclasses.replace(base.ae, steps=int(ae_steps)))
    if n_experts < 2 or n_experts & (n_experts - 1):
        raise InputError(f"n_experts must be a power of two >= 2, got {n_experts}", config)
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise InputError("evaluation output folder is not empty", out)
    out.mkdir(parents=True, exist_ok=True)
    tune_process(base.threads)
    device = load_device(base.device)
    sampler = Sampler(device, base.data)
    val = ValidationSet(sampler)
    # ---- the shared latent autoencoder
    ae_cfg = dataclasses.replace(base, name="ae", main=dataclasses.replace(base.main, steps=0),
                                 n_experts=n_experts, n_patterns=pattern_counts[0])
    log(f"evaluation: pre-training the shared latent autoencoder ({base.ae.steps} steps)")
    ae_card = Trainer(ae_cfg, out / "ae", progress=progress, sampler=sampler, val=val, log=log,
                      command="svbrdf-tool evaluate-training (shared AE)").run()
    ae_state = load_checkpoint(out / "ae" / "checkpoints" / "ae.pt")[0]["model"]
    budget_s = 60.0 * max_minutes
    plan = [(k, m) for k in pattern_counts for m in METHODS]
    if ablation_patterns is not None:
        plan += [(ablation_patterns, m) for m in ABLATIONS]
    results = []
    for k, method in plan:
        cfg = method_config(base, method, k, n_experts)
        name = f"K{k:02d}_{method}"
        elapsed = time.perf_counter() - t0
        if elapsed > budget_s:
            results.append({"method": method, "n_patterns": k, "status": "not run (time budget)"})
            continue
        log(f"evaluation: {name} (n = {cfg.n_experts}, {cfg.main.steps} steps) at {elapsed / 60:.1f} min")
        card = Trainer(cfg, out / name, progress=progress, sampler=sampler, val=val, ae_state=ae_state, log=log,
                       command=f"svbrdf-tool evaluate-training ({name})").run()
        v = card["validation"]["main"]
        results.append({
            "method": method, "n_patterns": k, "n_experts": cfg.n_experts, "status": "ok",
            "steps": card["steps"]["main"], "stopped_by": card["phases"]["main"]["stopped_by"],
            "val_loss": v["val_loss"], "val_d": v["val_d"], "val_s": v["val_s"],
            "val_weighted": v.get("val_weighted"), "wall_s": card["wall_s"]["main"],
            "steps_per_s": card["phases"]["main"]["steps_per_s"],
            "decoder_and_gating_params": _decoder_params(cfg),
            "used_experts": card["gating"]["used_experts"],
        })
    summary = {
        "config": base.name, "seed": base.seed, "device": {"name": device.name, "fingerprint": device.fingerprint},
        "n_val": len(val), "val_seed": base.data.val_seed, "n_experts": n_experts,
        "ae": {"steps": ae_card["steps"]["ae"], "validation": ae_card["validation"]["ae"],
               "wall_s": ae_card["wall_s"]["ae"]},
        "main_steps": base.main.steps, "batch": base.main.batch, "lr": base.main.lr, "recipe": recipe(base),
        "wall_minutes": round((time.perf_counter() - t0) / 60, 2),
        "torch_threads": torch.get_num_threads(),
        "results": results,
    }
    write_json_atomic(out / "results.json", summary)
    _write_csv(out / "results.csv", results)
    if doc_path is not None:
        write_doc(summary, Path(doc_path), pattern_counts, ablation_patterns)
    return summary


def recipe(cfg: TrainConfig) -> dict:
    """What every network of the sweep is trained with (schedule and losses), JSON-ready."""
    m, loss = cfg.main, cfg.loss
    return {"schedule": m.schedule, "warmup_steps": m.warmup_steps, "final_lr": m.final_lr, "loss_mode": loss.mode,
            "distill_steps": loss.distill_steps, "latent_weight": loss.latent_weight, "balance": loss.balance,
            "noise": cfg.data.noise, "ae_batch": cfg.ae.batch}


def _recipe_text(summary: dict) -> str:
    r = summary.get("recipe")
    if r is None:  # results.json of an older sweep
        return "the exact Pr(a)-weighted Eq. 3 loss unless noted"
    parts = []
    if r["warmup_steps"] or r["schedule"] != "constant":
        parts.append(f"{r['warmup_steps']} warm-up steps, then {r['schedule']} decay to {r['final_lr']:g} x lr")
    if r["distill_steps"]:
        parts.append(f"latent distillation (each decoder's latent against the AE encoder's latent of the true "
                     f"lumitexel) for the first {r['distill_steps']} steps")
    eq3 = "the exact Pr(a)-weighted Eq. 3 loss" if r["loss_mode"] == "exact" else f"the {r['loss_mode']} Eq. 3 loss"
    parts.append(eq3 + (" then" if r["distill_steps"] else "") + " unless noted"
                 + (f", with the latent term (weight {r['latent_weight']:g})" if r["latent_weight"] else "")
                 + (f" and a load-balance term ({r['balance']:g}) for the gated networks" if r["balance"] else ""))
    return "; ".join(parts)


def _claim(res, n: int) -> list[str]:
    """The paper's headline claim, checked on these numbers: the gated network at # = 12 against LDAE at # = 32."""
    get = lambda m, k: next((r["val_loss"] for r in res if r["method"] == m and r["n_patterns"] == k
                             and r["status"] == "ok"), None)
    lines = []
    for moe, ldae in (("moe", "ldae"), ("moe_pcainit", "ldae_pcainit")):
        a, b = get(moe, 12), get(ldae, 32)
        if a is None or b is None:
            continue
        verdict = "reaches" if a <= b else "does not reach"
        lines.append(f"- {_label(moe, n)} at # = 12: {a:.3f}; "
                     f"{_label(ldae, n)} at # = 32: {b:.3f}: the gated network **{verdict}** LDAE with 32 patterns "
                     f"({100 * (a / b - 1):+.1f} %).")
    return lines


def _write_csv(path: Path, results: list) -> None:
    cols = ["method", "n_patterns", "n_experts", "status", "steps", "val_loss", "val_d", "val_s", "val_weighted",
            "wall_s", "steps_per_s", "decoder_and_gating_params", "used_experts"]
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        for r in results:
            f.write(",".join("" if r.get(c) is None else str(r.get(c)) for c in cols) + "\n")


def _label(method: str, n: int) -> str:
    """The method's label with the sweep's expert count filled in."""
    return LABELS[method].replace("n experts", f"{n} experts").replace("n/2", f"{n // 2}")


def _cell(results, method, k, key="val_loss", fmt="{:.3f}"):
    for r in results:
        if r["method"] == method and r["n_patterns"] == k:
            return fmt.format(r[key]) if r["status"] == "ok" else "not run"
    return "-"


def write_doc(summary: dict, doc_path: Path, pattern_counts, ablation_patterns) -> None:
    """docs/evaluation.md-style page + ``<stem>_loss.png`` beside it."""
    # matplotlib is optional (the train extra): only the comparison's figure needs it
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after use("Agg"): no display is needed

    res = summary["results"]
    n = summary["n_experts"]
    png = doc_path.with_name(doc_path.stem + "_loss.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    for i, m in enumerate(METHODS):
        pts = [(r["n_patterns"], r["val_loss"]) for r in res if r["method"] == m and r["status"] == "ok"]
        if pts:
            ax.plot(*zip(*pts), "o--" if m.endswith("pcainit") else "o-", label=_label(m, n), color=f"C{i}")
    ax.set_xlabel("# physical patterns")
    ax.set_ylabel("validation loss (Eq. 3, top-1)")
    ax.set_yscale("log")
    ax.set_xticks(list(pattern_counts))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{summary['device']['name']}, {summary['main_steps']} steps x batch {summary['batch']}")
    fig.tight_layout()
    doc_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)

    head = "| method | " + " | ".join(f"# = {k}" for k in pattern_counts) + " |"
    sep = "|---|" + "---|" * len(pattern_counts)
    lines = [head, sep]
    for m in METHODS:
        label = _label(m, n)
        lines.append(f"| {label} | " + " | ".join(_cell(res, m, k) for k in pattern_counts) + " |")
    parts = [head.replace("method", "method: diffuse / specular terms"), sep]
    for m in METHODS:
        label = _label(m, n)
        parts.append(f"| {label} | " + " | ".join(
            f"{_cell(res, m, k, 'val_d')} / {_cell(res, m, k, 'val_s')}" for k in pattern_counts) + " |")
    abl = []
    if ablation_patterns is not None:
        abl = ["| variant (# = %d) | validation loss | steps/s | used experts |" % ablation_patterns,
               "|---|---|---|---|"]
        for m in ("moe", *ABLATIONS):
            r = next((r for r in res if r["method"] == m and r["n_patterns"] == ablation_patterns), None)
            if r is None:
                continue
            if r["status"] != "ok":
                abl.append(f"| {LABELS[m]} | {r['status']} | | |")
            else:
                abl.append(f"| {_label(m, n)} | {r['val_loss']:.3f} | "
                           f"{r['steps_per_s']:.1f} | {r['used_experts']} / {r['n_experts']} |")
    params = sorted({(r["method"], r["n_experts"], r["decoder_and_gating_params"]) for r in res
                     if r["status"] == "ok" and r["n_patterns"] == pattern_counts[0]})
    doc = [
        "# Evaluation: the paper's comparison at small scale",
        "",
        "Measured by `svbrdf-tool evaluate-training` (`svbrdf_tool/training/evaluation.py`); this page and",
        f"`{png.name}` are written by it. Raw numbers: `results.json` / `results.csv` in the run folder.",
        "",
        "## Setup",
        "",
        f"- Device `{summary['device']['name']}` (fingerprint `{summary['device']['fingerprint'][:12]}`),"
        f" config `{summary['config']}`.",
        f"- One latent autoencoder pre-trained once ({summary['ae']['steps']} steps, validation loss"
        f" {summary['ae']['validation']['val_loss']:.3f}) and shared, frozen, by every network below.",
        f"- Every network: {summary['main_steps']} Adam steps (lr {summary['lr']:g}) x batch {summary['batch']}"
        f" of fresh synthetic samples, {_recipe_text(summary)}, the same seed ({summary.get('seed', 0)}).",
        f"- Score: Eq. 3 (lambda_d = 1, lambda_s = 0.05) of the top-1 routed prediction on the same fixed"
        f" validation set ({summary['n_val']} samples, seed {summary['val_seed']}, fixed"
        f" {100 * summary.get('recipe', {}).get('noise', 0.05):g} % measurement noise); lower is better.",
        "- LDAE (2x): one decoder with hidden widths x sqrt(2) (about twice the parameters); PCA: one decoder"
        " on fixed PCA patterns, #/2 signed components split into +/- physical rows.",
        f"- Whole sweep: {summary['wall_minutes']:.1f} min wall clock, {summary['torch_threads']} torch thread(s)"
        " (steps/s below were measured while other jobs shared the CPU: they compare methods, they are no"
        " benchmark).",
        "",
        "## Validation loss (top-1, Eq. 3)",
        "",
        *lines,
        "",
        f"![validation loss against pattern count]({png.name})",
        "",
        "Diffuse (sum of squares over the groups) and specular (sum of squares of log(1 + x) over the LEDs)"
        " terms of the same predictions:",
        "",
        *parts,
        "",
        "Trainable parameters of decoders + gating at # = %d: " % pattern_counts[0]
        + ", ".join(f"{m} {p:,}" for m, _, p in params) + ".",
        "",
        "Wall clock per network, seconds (its main phase on the shared AE; one torch thread):",
        "",
        head, sep,
        *[f"| {_label(m, n)} | "
          + " | ".join(_cell(res, m, k, "wall_s", "{:.0f}") for k in pattern_counts) + " |" for m in METHODS],
        "",
    ]
    claim = _claim(res, n)
    if claim:
        doc += ["## The paper's claim: 12 gated patterns against 32 of LDAE", "", *claim, ""]
    if abl:
        doc += ["## Ablations: top-k loss, position input", "", *abl, ""]
    doc += ["## Reading", "", "<!-- reading -->", ""]
    old = doc_path.read_text() if doc_path.exists() else ""
    reading = ""
    if "<!-- reading -->" in old:  # keep a hand-written reading below the marker
        reading = old.split("<!-- reading -->", 1)[1].strip()
    text = "\n".join(doc)
    if reading:
        text += "\n" + reading + "\n"
    doc_path.write_text(text)
