"""The checkpoint manifest: any changed, added or missing file is refused before unpickling."""

import json

import pytest

from wmrmoe_ray.rllib.manifest import MANIFEST, ManifestError, verify_manifest, write_manifest


def _checkpoint(tmp_path):
    root = tmp_path / "checkpoint"
    (root / "learner_group").mkdir(parents=True)
    (root / "algorithm_state.pkl").write_bytes(b"\x80\x04state")
    (root / "learner_group" / "module.pt").write_bytes(b"weights" * 1000)
    write_manifest(root)
    return root


def test_an_intact_checkpoint_passes_and_lists_every_file(tmp_path):
    root = _checkpoint(tmp_path)
    verify_manifest(root)
    files = json.loads((root / MANIFEST).read_text())["files"]
    assert sorted(files) == ["algorithm_state.pkl", "learner_group/module.pt"]
    assert files["algorithm_state.pkl"]["bytes"] == 7


@pytest.mark.parametrize(
    ("tamper", "message"),
    [
        (lambda r: (r / "algorithm_state.pkl").write_bytes(b"\x80\x04evil!"), "SHA-256 mismatch"),
        (lambda r: (r / "learner_group" / "module.pt").write_bytes(b"weights" * 999 + b"xeights"), "differs"),
        (lambda r: (r / "extra.pkl").write_bytes(b"code"), "not in the checkpoint's manifest"),
        (lambda r: (r / "algorithm_state.pkl").unlink(), "missing"),
        (lambda r: (r / MANIFEST).unlink(), "--trust-checkpoint"),
        (lambda r: (r / MANIFEST).write_text("{not json"), "not a readable manifest"),
    ],
)
def test_a_changed_checkpoint_is_refused_naming_the_file(tmp_path, tamper, message):
    root = _checkpoint(tmp_path)
    tamper(root)
    with pytest.raises(ManifestError, match=message):
        verify_manifest(root)
