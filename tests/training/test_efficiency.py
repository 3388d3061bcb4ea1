"""The sample-efficiency parts of the trainer: sparse outputs, distillation, schedules, AE reuse."""

import dataclasses
import math

import pytest
import torch

from svbrdf_tool.cli import cli
from svbrdf_tool.errors import InputError
from svbrdf_tool.training.config import PhaseConfig, config_from_dict, load_config
from svbrdf_tool.training.losses import output_columns, sparse_terms
from svbrdf_tool.training.models import MLP, parameter_features
from svbrdf_tool.training.trainer import Trainer, scheduled_lr


def test_sparse_last_layer_equals_dense_columns():
    torch.manual_seed(0)
    mlp = MLP((8, 16, 40), 0.2).eval()
    x = torch.randn(5, 8)
    cols = torch.tensor([0, 3, 39, 17])
    torch.testing.assert_close(mlp(x, cols), mlp(x)[:, cols], rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_output_columns_make_an_unbiased_specular_sum():
    """The weighted sparse sum's mean over draws is the dense sum (the lobe set is exact, the rest sampled)."""
    gen = torch.Generator().manual_seed(1)
    N, G, L = 3, 4, 200
    spec = torch.rand(N, L, generator=gen) ** 8 * 50
    err = torch.rand(N, L, generator=gen)  # per-LED squared-error stand-in
    dense = err.sum(1)
    total = torch.zeros(N)
    draws = 4000
    for _ in range(draws):
        cols, leds, w = output_columns(spec, G, lobe_leds=2, sparse_leds=20, gen=gen)
        assert torch.equal(cols[:G], torch.arange(G)) and torch.equal(cols[G:] - G, leds)
        assert leds.unique().numel() == leds.numel()
        top = spec.topk(2, dim=1).indices.unique()
        assert torch.isin(top, leds[w == 1]).all()
        total += (w * err[:, leds]).sum(1)
    torch.testing.assert_close(total / draws, dense, rtol=0.02, atol=0)


def test_sparse_terms_with_every_led_is_eq3():
    y = torch.randn(2, 3 + 5)
    d, ls = torch.randn(2, 3), torch.randn(2, 5)
    ld, lsp = sparse_terms(y, d, ls, torch.ones(5), 3)
    torch.testing.assert_close(ld, ((y[:, :3] - d) ** 2).sum(1))
    torch.testing.assert_close(lsp, ((y[:, 3:] - ls) ** 2).sum(1))


def test_parameter_features_are_frame_symmetric():
    n = torch.tensor([[0.0, 0.0, 1.0]])
    t = torch.tensor([[1.0, 0.0, 0.0]])
    b = torch.linalg.cross(n, t, dim=-1)
    one = lambda v: torch.tensor([v])
    f = lambda tt, ax, ay: parameter_features(torch.zeros(1, 3), n, tt, one(ax), one(ay), one(0.5), one(2.0))
    torch.testing.assert_close(f(t, 0.01, 0.2), f(-t, 0.01, 0.2))
    torch.testing.assert_close(f(t, 0.01, 0.2), f(b, 0.2, 0.01))
    assert not torch.allclose(f(t, 0.01, 0.2), f(t, 0.2, 0.01))


def test_schedule_warms_up_and_decays_to_the_budget():
    ph = PhaseConfig(steps=1000, batch=4, lr=1e-3, warmup_steps=10, schedule="cosine", final_lr=0.1)
    assert scheduled_lr(ph, 0, 0, 60) == pytest.approx(1e-4)
    assert scheduled_lr(ph, 9, 0, 60) == pytest.approx(1e-3, rel=1e-3)
    assert scheduled_lr(ph, 500, 0, 60) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))
    # half the wall-clock budget gone at step 100: the decay follows the clock
    assert scheduled_lr(ph, 100, 30, 60) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))
    assert scheduled_lr(ph, 100, 90, 60) == pytest.approx(1e-4)
    const = dataclasses.replace(ph, schedule="constant", warmup_steps=0)
    assert scheduled_lr(const, 999, 59, 60) == 1e-3


def _tiny(**loss):
    d = load_config("tiny").to_json()
    d["loss"].update(loss)
    return config_from_dict(d)


@pytest.mark.slow
def test_sparse_and_distilled_tiny_runs_train(tmp_path):
    cfg = _tiny(sparse_leds=64, lobe_leds=4, latent_weight=0.5, distill_steps=10, balance=0.1)
    seen = {}
    t = Trainer(cfg, tmp_path / "run", progress=False, log=lambda m: None)
    t.on_step = lambda phase, step: seen.setdefault(phase, step)
    card = t.run()
    assert card["steps"]["main"] == cfg.main.steps
    for phase in ("ae", "main"):
        v = card["validation"][phase]["val_loss"]
        assert math.isfinite(v)


@pytest.mark.slow
def test_ae_phase_then_ae_from(tmp_path):
    ae_dir, main_dir = tmp_path / "ae", tmp_path / "main"
    cli.main(["train", "--config", "tiny", "--out", str(ae_dir), "--phase", "ae", "--quiet"], standalone_mode=False)
    assert (ae_dir / "checkpoints" / "ae.pt").is_file() and not (ae_dir / "card.json").exists()
    cli.main(["train", "--config", "tiny", "--out", str(main_dir), "--ae-from", str(ae_dir), "--quiet"],
             standalone_mode=False)
    card = __import__("json").loads((main_dir / "card.json").read_text())
    assert card["phases"]["ae"]["reused_from"] == str(ae_dir)
    assert card["phases"]["ae"]["steps"] == load_config("tiny").ae.steps
    assert "--phase ae" in card["phases"]["ae"]["command"]


@pytest.mark.slow
def test_ae_from_refuses_another_autoencoder(tmp_path):
    ae_dir = tmp_path / "ae"
    cli.main(["train", "--config", "tiny", "--out", str(ae_dir), "--phase", "ae", "--quiet"], standalone_mode=False)
    d = load_config("tiny").to_json()
    d["arch"]["latent_dim"] = 8
    cfg = config_from_dict(d)
    with pytest.raises(InputError, match="arch.latent_dim"):
        Trainer(cfg, tmp_path / "main", progress=False, ae_from=ae_dir, log=lambda m: None).run()


def test_new_loss_keys_are_checked():
    for bad in ({"sparse_leds": -1}, {"balance": -0.5}, {"distill_steps": -3}):
        d = load_config("tiny").to_json()
        d["loss"].update(bad)
        with pytest.raises(InputError):
            config_from_dict(d)
    d = load_config("tiny").to_json()
    d["main"]["schedule"] = "linear"
    with pytest.raises(InputError, match="schedule"):
        config_from_dict(d)


def _state(run, phase):
    return torch.load(run / "checkpoints" / f"{phase}.pt", weights_only=False)["model"]


@pytest.mark.slow
def test_warm_start_keeps_the_latent_space_and_the_network(tmp_path):
    """--init-from --freeze-encoder trains only the latent transform; --init-from on the main phase
    starts from the earlier network (not from scratch) under the new transform."""
    first, ae2, second = tmp_path / "first", tmp_path / "ae2", tmp_path / "second"
    cli.main(["train", "--config", "tiny", "--out", str(first), "--quiet"], standalone_mode=False)
    cli.main(["train", "--config", "tiny", "--out", str(ae2), "--phase", "ae", "--init-from", str(first),
              "--freeze-encoder", "--quiet"], standalone_mode=False)
    a, b = _state(first, "ae"), _state(ae2, "ae")
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith("latent_transform."))
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("latent_transform."))
    cli.main(["train", "--config", "tiny", "--out", str(second), "--ae-from", str(ae2), "--init-from", str(first),
              "--quiet"], standalone_mode=False)
    card = __import__("json").loads((second / "card.json").read_text())
    assert card["phases"]["main"]["init_from"] == str(first)
    assert "--freeze-encoder" in card["phases"]["ae"]["command"]
    first_card = __import__("json").loads((first / "card.json").read_text())
    # same validation set: the warm start continues from the first network, so it is no worse
    assert card["validation"]["main"]["val_loss"] <= first_card["validation"]["main"]["val_loss"] * 1.05
    m = _state(second, "main")
    assert all(torch.equal(m[k], b[k]) for k in m if k.startswith("latent_transform."))


def test_freeze_encoder_needs_an_ae_to_continue(tmp_path):
    with pytest.raises(Exception, match="--freeze-encoder"):
        cli.main(["train", "--config", "tiny", "--out", str(tmp_path / "x"), "--phase", "ae", "--freeze-encoder",
                  "--quiet"], standalone_mode=False)
    with pytest.raises(InputError, match="--init-from: no main checkpoint"):
        Trainer(load_config("tiny"), tmp_path / "y", progress=False, init_from=tmp_path, log=lambda m: None).run()
