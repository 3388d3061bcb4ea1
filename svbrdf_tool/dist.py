"""Scale-out on Ray (optional extra ``dist``): tiles of texels as tasks on actors.

Each actor holds one ONNX Runtime session and the device rig (a
:class:`~svbrdf_tool.chunks.ChunkProcessor`) and processes chunks of
texels (inference + GGX fit); results come back in order and are assembled into
the same maps as the local executor.  The chunking is the same as the local
executor's, and the fit of a texel does not depend on the other texels of its
chunk, so both executors produce the same maps (tested).

Cluster use: start Ray on the machines (``ray start --head`` on one,
``ray start --address HEAD:6379`` on the others), make the model folder and the
scans readable at the same paths on every node (shared storage), then
``svbrdf-tool batch --executor ray --address HEAD:6379 ...``.  Without
``--address`` a local Ray instance is started on this machine.  Where the
cluster has GPUs, actors ask for one GPU each and ONNX Runtime uses CUDA.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import numpy as np

from .chunks import ChunkProcessor
from .errors import InputError, SvbrdfError
from .inference import load_model
from .physics import Rig


def _ray():
    try:
        import ray  # the optional dist extra: imported only when the Ray executor is asked for
    except ImportError:
        raise InputError("the ray executor needs Ray: pip install 'svbrdf-tool[dist]'") from None
    return ray


CONNECT_TIMEOUT_S = 5.0
"""How long :func:`init_ray` waits for a TCP connection to ``HOST:PORT`` before refusing the address
(``ray.init`` itself retries an unreachable address for minutes, logging to stderr)."""


def _probe(address: str) -> None:
    """Refuse ``HOST:PORT`` (or ``ray://HOST:PORT``) when nothing accepts a TCP connection there."""
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto" and other forms Ray resolves itself
    try:
        socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise SvbrdfError(f"cannot reach the Ray cluster at {address} ({e.strerror or e}); start it with "
                          f"'ray start --head' or check --address") from None


def init_ray(address: str | None = None):
    """Connect to ``address`` or start a local Ray instance (once per process)."""
    ray = _ray()
    if not ray.is_initialized():
        kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if address:
            _probe(address)
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=os.cpu_count() or 1, **kwargs)
    return ray


def _actor_class(ray):
    @ray.remote
    class ChunkActor:
        def __init__(self, model_dir, device, patterns, n_experts, threads, sparse=True, refine=False, fit_config=None):
            net = load_model(model_dir, threads=threads)
            self.proc = ChunkProcessor(net, Rig.from_device(device), patterns, n_experts, workers=1,
                                       led_intensity_rgb=device.led_intensity, sparse=sparse, refine=refine,
                                       fit_config=fit_config)

        def process(self, gray, positions_mm, rgb):
            return self.proc(gray, positions_mm, rgb)

    return ChunkActor


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[-1].strip() if text else type(e).__name__


def run_chunks(model_dir, device, patterns, n_experts, chunks, address=None, actors=None, threads=1, sparse=True,
               refine=False, fit_config=None):
    """Process ``chunks`` (an iterable of ``(gray, positions_mm, rgb)``) on Ray actors; yields results in order.

    ``model_dir`` is sent as an absolute path: on a cluster it must name the same
    folder on every node (shared storage).  An exception raised on an actor (an
    :class:`SvbrdfError` for bad input) is re-raised here as itself, not wrapped in
    Ray's remote traceback; an actor that dies (its node lost, killed for memory, a
    model that does not load there) is an :class:`SvbrdfError` naming the Ray error
    in one line.  ``sparse``, ``refine`` and ``fit_config`` as for :class:`~svbrdf_tool.chunks.ChunkProcessor`;
    the results are its :class:`~svbrdf_tool.chunks.ChunkResult`.
    """
    ray = init_ray(address)
    from ray.exceptions import RayActorError, RayTaskError  # Ray is optional (init_ray above said so if missing)

    model_dir = Path(model_dir).absolute()
    resources = ray.cluster_resources()
    gpus = int(resources.get("GPU", 0))
    n = actors or max(1, int(resources.get("CPU", 1)) // max(threads, 1))
    Actor = _actor_class(ray)
    opts = {"num_cpus": threads}
    if gpus:
        opts["num_gpus"] = max(gpus / n, 0.01)
    pool = [Actor.options(**opts).remote(str(model_dir), device, np.asarray(patterns), n_experts, threads, sparse, refine,
                                         fit_config) for _ in range(n)]
    from ray.util import ActorPool  # Ray is optional

    try:
        yield from ActorPool(pool).map(lambda a, c: a.process.remote(*c), chunks)
    except RayTaskError as e:
        cause = getattr(e, "cause", None)
        if isinstance(cause, BaseException):  # the actor's own exception, as the local executor raises it
            raise cause from None
        raise
    except RayActorError as e:
        raise SvbrdfError(f"a Ray actor died: {_one_line(e)}") from None
    finally:
        for a in pool:
            ray.kill(a)
