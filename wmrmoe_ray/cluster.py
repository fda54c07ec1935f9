"""Connecting to Ray: a local embedded runtime by default, or an existing cluster by address.

Checks that can fail cheaply (a malformed or unreachable address) run before ``ray.init`` so that
a typo costs a second, not a timeout.
"""

from __future__ import annotations

import os
import socket
from typing import Any


class ClusterError(RuntimeError):
    """The Ray cluster named by ``--address`` cannot be used."""


def check_address(address: str | None, timeout_s: float = 5.0) -> None:
    """Raise ClusterError unless ``address`` is None, ``auto`` or a reachable ``host:port``."""
    if address in (None, "", "local", "auto"):
        return
    target = address
    if target.startswith("ray://"):
        target = target[len("ray://") :]
    if "://" in target:
        raise ClusterError(
            f"--address {address!r}: use the GCS address host:port (e.g. 127.0.0.1:6379) or "
            "ray://host:10001; the http://...:8265 dashboard address is for `ray job submit`."
        )
    host, sep, port_s = target.rpartition(":")
    if not sep or not host or not port_s.isdigit():
        raise ClusterError(f"--address {address!r} is not host:port (e.g. 127.0.0.1:6379).")
    try:
        with socket.create_connection((host, int(port_s)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise ClusterError(
            f"cannot reach a Ray cluster at {address} ({exc}). Start one with "
            "`ray start --head --port 6379`, check the address, or omit --address to run on a "
            "local Ray."
        ) from None


def init_ray(address: str | None, *, num_cpus: int | None = None, quiet: bool = True) -> Any:
    """``ray.init`` for our commands: connect to ``address`` (or ``$RAY_ADDRESS``, set inside Ray
    jobs); with neither, start a new local runtime."""
    import ray

    if ray.is_initialized():
        return ray
    # Inside `ray job submit`, the job supervisor sets RAY_ADDRESS: use the job's cluster.
    address = address or os.environ.get("RAY_ADDRESS") or None
    kwargs: dict[str, Any] = {
        "include_dashboard": False,
        "log_to_driver": not quiet,
        "configure_logging": True,
        "logging_level": "WARNING",
    }
    if address in (None, "", "local"):
        # "local" starts a new runtime even when a `ray start` cluster runs on this machine
        # (plain ray.init() would attach to it)
        kwargs["address"] = "local"
        kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
        kwargs["runtime_env"] = {"env_vars": {"PYTHONHASHSEED": "0"}}
    else:
        # On a cluster, keep the job's own runtime env (``ray job submit --working-dir``): passing
        # another one here makes Ray set up a merged env and re-extract the working dir while
        # this driver imports from it (seen: a FileNotFoundError on a module of the package).
        kwargs.pop("include_dashboard")
        kwargs["address"] = address
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError) as exc:
        raise ClusterError(
            f"could not connect to Ray at {address or 'a local runtime'}: {exc}. Start a cluster "
            "with `ray start --head`, or omit --address to run locally."
        ) from exc
    return ray
