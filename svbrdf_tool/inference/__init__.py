"""Inference runtime: model packages and chunked ONNX Runtime inference (no torch, no onnx).

    net = load_model("models/default")             # validates card.json + model.onnx + patterns.npy
    net.check(device, patterns_sha256)             # MismatchError if the scan is not the model's
    for rows, out in net.iter_chunks(gray, positions_mm):   # gray (N, K) device units
        out["diffuse"] (n, G), out["specular"] (n, L), out["expert"] (n,), out["gate"] (n,)

See docs/inference.md (figures, session options, thread safety) and
docs/model-contract.md (the graph's inputs and outputs).
"""

from .package import DEFAULT_CHUNK, OUTPUTS, ModelPackage, file_sha256, load_model, read_card
from .session import DEFAULT_THREADS, available_providers, open_session, session_options

__all__ = ["DEFAULT_CHUNK", "DEFAULT_THREADS", "OUTPUTS", "ModelPackage", "available_providers", "file_sha256",
           "load_model", "open_session", "read_card", "session_options"]
