"""Training of the gated mixture-of-experts capture network and its baselines (torch only).

Modules
-------
models      the torch modules (latent autoencoder, pattern layer, gating, decoder bank,
            LDAE) and :func:`~svbrdf_tool.training.models.export_weights` (docs/model-contract.md)
data        on-the-fly synthetic lumitexels from the shared physics
config      the training configs (JSON files in ``configs/``)
checkpoint  safe checkpoints (``torch.load(weights_only=True)``) and run directories
trainer     the two training phases (latent autoencoder, main network), resume, logs
gating_stats per-expert statistics on the validation set
pca         PCA lighting patterns (the baseline)
evaluation  the paper's comparison at small scale (docs/evaluation.md)

Nothing outside this package imports torch at module level; the physics (``physics/_xp.py``, ``Rig.to_torch``)
and the exporter import it inside the functions that take tensors (docs/design.md section 5).
"""
