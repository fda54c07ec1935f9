"""The policy file beside every checkpoint: ``wmrmoe_policy.pt`` (Ray-free, tensors only).

RLlib's checkpoint state is pickled (loading it runs code: load only trusted checkpoints). The
policy file holds the module's tensors and the resolved method and env configs as plain data and is
read with ``torch.load(weights_only=True)``, which is what ``wmrmoe eval`` uses.
"""

from __future__ import annotations

import io
import os
from typing import Any

import torch

POLICY_FILE = "wmrmoe_policy.pt"

# checkpoint directory -> its policy file's bytes, where they came through Ray (an eval actor on a
# node that cannot see the driver's disk): load_policy_payload reads these before the disk
_PRELOADED: dict[str, bytes] = {}


def read_policy_bytes(path: str) -> bytes:
    """The bytes of ``path/wmrmoe_policy.pt`` (in the driver, to send them to remote actors)."""
    with open(os.path.join(path, POLICY_FILE), "rb") as f:
        return f.read()


def preload(path: str, data: bytes) -> None:
    """Make ``path``'s policy file available in this process without its disk (:data:`_PRELOADED`)."""
    _PRELOADED[os.path.normpath(path)] = data


def is_preloaded(path: str) -> bool:
    return os.path.normpath(path) in _PRELOADED


def resolve_checkpoint_dir(path: str) -> str:
    """A checkpoint directory, or a run directory whose ``checkpoint/`` is one (its policy file on
    disk, or preloaded)."""
    if is_preloaded(path) or os.path.isfile(os.path.join(path, POLICY_FILE)):
        return path
    inner = os.path.join(path, "checkpoint")
    if os.path.isfile(os.path.join(inner, POLICY_FILE)):
        return inner
    return path


def save_policy(
    path: str,
    module_state: dict[str, Any],
    method: dict[str, Any],
    env_config: dict[str, Any],
    algo: str = "wmrmoe",
) -> None:
    """Write ``path/wmrmoe_policy.pt`` (atomically) from a module state dict (tensors or arrays).

    ``algo`` names what trained it (``wmrmoe train --algo``); ``method`` is then that algorithm's
    config (the method's, or a baseline's)."""
    state = {k: torch.as_tensor(v).detach().cpu().clone() for k, v in module_state.items()}
    payload = {
        "format": "wmrmoe_policy/1",
        "algo": algo,
        "method": method,
        "env_config": env_config,
        "state_dict": state,
    }
    tmp = os.path.join(path, f".{POLICY_FILE}.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, os.path.join(path, POLICY_FILE))


def load_policy_payload(path: str) -> dict[str, Any]:
    file = os.path.join(path, POLICY_FILE)
    data = _PRELOADED.get(os.path.normpath(path))
    if data is None and not os.path.isfile(file):
        raise ValueError(f"{path!r} holds no {POLICY_FILE}; pass a checkpoint written by `wmrmoe train`.")
    try:
        source = io.BytesIO(data) if data is not None else file
        payload = torch.load(source, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated or corrupt file
        raise ValueError(f"{file!r} is corrupt or unreadable ({exc}); use another checkpoint.") from None
    if not isinstance(payload, dict) or payload.get("format") != "wmrmoe_policy/1":
        raise ValueError(f"{file!r} is not a wmrmoe policy file (format mismatch).")
    return payload


def payload_algo(payload: dict[str, Any]) -> str:
    """The algorithm that wrote a policy file (files written before ``--algo`` existed: ``wmrmoe``)."""
    return str(payload.get("algo", "wmrmoe"))


def checkpoint_payload(path: str) -> dict[str, Any] | None:
    """The policy file of a checkpoint or run directory ``path``, or None where it has none or it
    cannot be read (the loader that takes ``path`` then says which)."""
    ckpt = resolve_checkpoint_dir(path)
    if not (is_preloaded(ckpt) or os.path.isfile(os.path.join(ckpt, POLICY_FILE))):
        return None
    try:
        return load_policy_payload(ckpt)
    except ValueError:
        return None
