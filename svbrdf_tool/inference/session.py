"""ONNX Runtime sessions for model packages: options, execution providers, input checks.

Settings measured on the project's 2-core CPU machine (docs/inference.md):
``intra_op_num_threads`` = 2 (configurable), ``inter_op_num_threads`` = 1,
sequential execution, ``ORT_ENABLE_ALL`` graph optimisation, denormals flushed to
zero, no CPU memory arena.  The CUDA execution provider is used first when this onnxruntime build
has it (``onnxruntime-gpu``); nodes it lacks (the sequence ops of the expert
loop) fall back to the CPU provider inside the same session.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import InputError

DEFAULT_THREADS = 2


def available_providers() -> list[str]:
    """Execution providers to use, in order: CUDA first when present, then CPU."""
    import onnxruntime as ort  # on first use: training and the simulator run without onnxruntime

    have = ort.get_available_providers()
    order = [p for p in ("CUDAExecutionProvider",) if p in have]
    return order + ["CPUExecutionProvider"]


def session_options(threads: int = DEFAULT_THREADS, spinning: bool = True, arena: bool = False):
    """The ``onnxruntime.SessionOptions`` used for every model package.

    Parameters
    ----------
    threads : int >= 1
        Intra-op threads (one matrix product spread over them).
    spinning : bool
        Let idle pool threads spin; set False when other processes share the cores.
    arena : bool
        ONNX Runtime's CPU memory arena, which keeps the largest chunk's buffers between
        runs.  Off by default: peak RSS at 16,384 rows of the default model is ~3.4 GB
        without it and ~5.2 GB with it, at the same speed (docs/inference.md).
    """
    import onnxruntime as ort  # on first use: training and the simulator run without onnxruntime

    if int(threads) < 1:
        raise InputError(f"threads must be >= 1, got {threads}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.enable_cpu_mem_arena = bool(arena)
    so.log_severity_level = 3  # errors only: the `specular_leds` default initializer warns at every load
    so.add_session_config_entry("session.set_denormal_as_zero", "1")
    if not spinning:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return so


def open_session(path: str | os.PathLike, threads: int = DEFAULT_THREADS, providers=None, spinning: bool = True,
                 arena: bool = False):
    """An ``onnxruntime.InferenceSession`` for ``path``; a file ONNX Runtime cannot load is an :class:`InputError`."""
    import onnxruntime as ort  # on first use: training and the simulator run without onnxruntime

    path = Path(path)
    if not path.is_file():
        raise InputError("model file not found", path)
    try:
        return ort.InferenceSession(os.fspath(path), session_options(threads, spinning, arena),
                                    providers=list(providers) if providers else available_providers())
    except InputError:
        raise
    except Exception as e:  # onnxruntime raises its own Fail/InvalidProtobuf/... classes
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if "failed:" in msg:
            msg = msg.split("failed:", 1)[1].strip()
        raise InputError(f"not a loadable ONNX model ({msg[:160]})", path) from None
