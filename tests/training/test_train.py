"""The training script on the tiny config: runs, its loss falls, resume and seeds are exact."""

import csv
import dataclasses
import json
import pickle

import numpy as np
import pytest
import torch

from svbrdf_tool.cli import cli
from svbrdf_tool.errors import InputError
from svbrdf_tool.patterns import load_patterns, patterns_sha256
from svbrdf_tool.training.checkpoint import load_checkpoint, load_trained_model
from svbrdf_tool.training.config import config_from_dict, load_config
from svbrdf_tool.training.models import export_weights, numpy_forward
from svbrdf_tool.training.trainer import Trainer, train

# see test_models.py: BN folded in float64, float32 through ~10 layers
RTOL_FOLD = 1e-4


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "tiny"
    cli.main(["train", "--config", "tiny", "--out", str(out), "--quiet"], standalone_mode=False)
    return out


@pytest.mark.slow
def test_tiny_run_writes_everything(tiny_run):
    for name in ("config.json", "losses.csv", "validation.csv", "loss_curve.png", "model.pt", "model.json",
                 "patterns.npy", "card.json", "gating_stats.npz", "gating_stats.json", "checkpoints/ae.pt",
                 "checkpoints/ae.json", "checkpoints/main.pt", "checkpoints/main.json"):
        assert (tiny_run / name).is_file(), name
    card = json.loads((tiny_run / "card.json").read_text())
    p = load_patterns(tiny_run / "patterns.npy", 768)
    assert p.shape == (8, 768) and card["patterns_sha256"] == patterns_sha256(p)
    assert card["steps"] == {"ae": 150, "main": 150}
    assert card["device"]["n_leds"] == 768 and len(card["device"]["fingerprint"]) == 64
    assert "svbrdf-tool train --config tiny" in card["command"]
    stats = json.loads((tiny_run / "gating_stats.json").read_text())
    assert sum(stats["counts"]) == stats["n_val"] == 256 and len(stats["counts"]) == 4
    npz = np.load(tiny_run / "gating_stats.npz")
    assert npz["mean_specular"].shape == (4, 768) and npz["hist_counts"].sum() == 256


@pytest.mark.slow
def test_tiny_loss_falls(tiny_run):
    rows = _rows(tiny_run / "losses.csv")
    for phase in ("ae", "main"):
        loss = np.array([float(r["loss"]) for r in rows if r["phase"] == phase])
        assert loss[-20:].mean() < 0.8 * loss[:20].mean(), phase
    val = [r for r in _rows(tiny_run / "validation.csv") if r["phase"] == "main"]
    assert float(val[-1]["val_loss"]) < float(val[0]["val_loss"])


@pytest.mark.slow
def test_trained_model_export_parity(tiny_run):
    model, meta = load_trained_model(tiny_run)
    assert meta["patterns_sha256"] == patterns_sha256(np.load(tiny_run / "patterns.npy"))
    gen = torch.Generator().manual_seed(5)
    m = torch.rand(300, 8, generator=gen) * 2
    pos = (torch.rand(300, 3, generator=gen) * 200 - 100) if model.arch.use_position else None
    d_t, s_t, e_t, g_t = (t.numpy() for t in model.predict(m, pos))
    d_n, s_n, e_n, g_n = numpy_forward(export_weights(model), m.numpy(), None if pos is None else pos.numpy())
    np.testing.assert_array_equal(e_n, e_t)
    np.testing.assert_allclose(d_n, d_t, rtol=RTOL_FOLD, atol=1e-4)
    np.testing.assert_allclose(s_n, s_t, rtol=RTOL_FOLD, atol=1e-3)


def _small(**kw):
    cfg = load_config("tiny")
    short = dataclasses.replace(cfg.ae, steps=12)
    return dataclasses.replace(cfg, ae=short, main=dataclasses.replace(cfg.main, steps=12), val_every=5,
                               checkpoint_minutes=1e-6, **kw)


class _Stop(Exception):
    pass


@pytest.mark.slow
def test_resume_reproduces_uninterrupted(tmp_path):
    cfg = _small()
    train(cfg, tmp_path / "a", progress=False, command="test")
    for phase, at in (("ae", 7), ("main", 5)):
        t = Trainer(cfg, tmp_path / f"b_{phase}", progress=False, command="test")

        def hook(ph, step, _p=phase, _at=at):
            if ph == _p and step == _at:
                raise _Stop

        t.on_step = hook
        with pytest.raises(_Stop):
            t.run()
        train(cfg, tmp_path / f"b_{phase}", resume=True, progress=False, command="test")
        a = torch.load(tmp_path / "a" / "model.pt", weights_only=True)["model"]
        b = torch.load(tmp_path / f"b_{phase}" / "model.pt", weights_only=True)["model"]
        for k in a:
            assert torch.equal(a[k], b[k]), (phase, k)
        la = [r["loss"] for r in _rows(tmp_path / "a" / "losses.csv")]
        lb = [r["loss"] for r in _rows(tmp_path / f"b_{phase}" / "losses.csv")]
        assert la == lb


@pytest.mark.slow
def test_seed_determinism(tmp_path):
    train(_small(), tmp_path / "s0", progress=False)
    train(_small(), tmp_path / "s0b", progress=False)
    train(_small(seed=1), tmp_path / "s1", progress=False)
    loss = lambda d: [r["loss"] for r in _rows(tmp_path / d / "losses.csv")]
    assert loss("s0") == loss("s0b")
    assert loss("s0") != loss("s1")
    assert np.array_equal(np.load(tmp_path / "s0" / "patterns.npy"), np.load(tmp_path / "s0b" / "patterns.npy"))


@pytest.mark.slow
def test_refuses_nonempty_out_and_changed_config(tmp_path):
    cfg = _small()
    train(cfg, tmp_path / "r", progress=False)
    with pytest.raises(InputError, match="--resume"):
        train(cfg, tmp_path / "r", progress=False)
    with pytest.raises(InputError, match="different config"):
        train(dataclasses.replace(cfg, seed=3), tmp_path / "r", resume=True, progress=False)


@pytest.mark.slow
def test_resume_continues_runs_only(tmp_path):
    """--resume writes into a training run, a new folder or an empty one, never into another folder's files; the
    run keeps the command that started it and lists the resumptions after it."""
    cfg = _small()
    other = tmp_path / "scan" / "frames"
    other.mkdir(parents=True)
    (other / "0000.exr").write_bytes(b"frame")
    with pytest.raises(InputError, match="no training run here"):
        train(cfg, other, resume=True, progress=False)
    assert sorted(p.name for p in other.iterdir()) == ["0000.exr"]
    (other / "config.json").write_text('{"config": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(InputError, match="nested deeper"):
        train(cfg, other, resume=True, progress=False)
    (other / "config.json").write_text('{"settings": {}}')
    with pytest.raises(InputError, match="not a training run"):
        train(cfg, other, resume=True, progress=False)
    assert sorted(p.name for p in other.iterdir()) == ["0000.exr", "config.json"]

    train(cfg, tmp_path / "fresh", resume=True, progress=False, command="first")  # new folder: starts
    card = train(cfg, tmp_path / "fresh", resume=True, progress=False, command="again")
    doc = json.loads((tmp_path / "fresh" / "config.json").read_text())
    assert doc["command"] == card["command"] == "first"
    assert doc["resumed"] == card["resumed"] == ["again"]


class _Evil:
    def __reduce__(self):
        return (print, ("pickle ran",))


def test_checkpoint_refuses_arbitrary_pickle(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"x": _Evil()}, path)
    with pytest.raises(InputError, match="safely"):
        load_checkpoint(path)


def test_config_errors(tmp_path):
    good = json.loads(load_config.__globals__["CONFIG_DIR"].joinpath("tiny.json").read_text())
    with pytest.raises(InputError, match="unknown key"):
        config_from_dict({**good, "bogus": 1})
    with pytest.raises(InputError, match="power of two"):
        config_from_dict({**good, "n_experts": 3})
    with pytest.raises(InputError, match="unknown key"):
        config_from_dict({**good, "ae": {**good["ae"], "stepz": 3}})
    with pytest.raises(InputError, match="presets"):
        load_config("no-such-config")
    assert load_config("default").n_patterns == 12 and load_config("paper").n_experts == 128
