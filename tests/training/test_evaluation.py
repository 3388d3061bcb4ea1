"""The small-scale evaluation: method definitions, PCA patterns, and an end-to-end smoke run."""

import json

import numpy as np
import pytest
import torch

from svbrdf_tool.device import load_device
from svbrdf_tool.patterns import LEVELS
from svbrdf_tool.training.config import load_config
from svbrdf_tool.training.data import DataConfig, Sampler
from svbrdf_tool.training.evaluation import METHODS, _decoder_params, method_config, run_evaluation
from svbrdf_tool.training.pca import pca_patterns


def test_method_configs():
    base = load_config("eval-mini")
    c = {m: method_config(base, m, 8, 8) for m in (*METHODS, "moe_topk", "moe_position")}
    assert c["moe"].n_experts == 8 and c["moe_half"].n_experts == 4
    assert c["ldae"].n_experts == c["ldae_2x"].n_experts == c["pca"].n_experts == c["ldae_pcainit"].n_experts == 1
    assert c["moe_pcainit"].pattern_init == "pca" and c["moe_pcainit"].patterns == "learned"
    assert c["pca"].patterns == "pca" and c["moe"].patterns == "learned"
    ratio = _decoder_params(c["ldae_2x"]) / _decoder_params(c["ldae"])
    assert 1.8 < ratio < 2.2  # "2x capacity"
    assert c["moe_topk"].loss.mode == "topk" and c["moe_position"].arch["use_position"]


def test_pca_patterns_are_physical_pairs():
    s = Sampler(load_device("lightstage-mini"), DataConfig())
    p = pca_patterns(s, 6, torch.Generator().manual_seed(0), n_samples=512)
    assert p.shape == (6, 768) and p.dtype == np.float32
    assert p.min() >= 0 and p.max() <= 1
    assert np.allclose(p * LEVELS, np.round(p * LEVELS), atol=1e-3)
    for i in range(0, 6, 2):
        assert not np.any((p[i] > 0) & (p[i + 1] > 0))  # P+ and P- have disjoint support
        assert max(p[i].max(), p[i + 1].max()) == 1.0


@pytest.mark.slow
def test_evaluation_smoke(tmp_path):
    doc = tmp_path / "docs" / "evaluation.md"
    s = run_evaluation(tmp_path / "ev", doc, pattern_counts=(4,), main_steps=3, ae_steps=3, ablation_patterns=4,
                       n_experts=4, log=lambda m: None)
    assert [r["status"] for r in s["results"]] == ["ok"] * 9
    assert doc.is_file() and (tmp_path / "docs" / "evaluation_loss.png").is_file()
    text = doc.read_text()
    assert "| LDAE |" in text and "Wall clock per network" in text
    assert "latent distillation" in text and s["recipe"]["distill_steps"] > 0  # eval-mini trains as default does
    assert "The paper's claim" not in text  # needs # = 12 and 32
    assert json.loads((tmp_path / "ev" / "results.json").read_text())["results"][0]["method"] == "moe"


def test_the_papers_claim_is_read_from_the_numbers():
    from svbrdf_tool.training.evaluation import _claim

    row = lambda m, k, v: {"method": m, "n_patterns": k, "status": "ok", "val_loss": v}
    lines = _claim([row("moe", 12, 2.0), row("ldae", 32, 2.1), row("moe_pcainit", 12, 1.9),
                    row("ldae_pcainit", 32, 1.8)], 8)
    assert len(lines) == 2 and "**reaches**" in lines[0] and "**does not reach**" in lines[1]
    assert "(-4.8 %)" in lines[0] and "(+5.6 %)" in lines[1]
