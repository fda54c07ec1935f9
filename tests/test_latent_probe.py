import json

import numpy as np
import pytest
import torch

from wmrmoe_ray.core.layout import DEFAULT_LAYOUT
from wmrmoe_ray.offline import latent_probe, wm_check

from .test_wm_check import _args


@pytest.fixture(scope="module")
def tiny_check(tmp_path_factory):
    out = tmp_path_factory.mktemp("probe") / "check"
    assert wm_check.main(_args(out)) == 0
    return out


def test_errors_in_physical_units():
    off, scale = DEFAULT_LAYOUT.offsets_scales()
    raw = np.zeros((2, 30))
    raw[:, 1], raw[:, 6], raw[0, 10] = 4.0, 20.0, 1.0  # only row 0's nearest slot holds a vehicle
    obs = torch.as_tensor((raw - off) / scale, dtype=torch.float32)
    obs[1, 6:12] = 0.0
    rec = obs.clone()
    rec[:, 1] += 0.5 / scale[1]  # 0.5 m off laterally in both rows
    rec[:, 6] += 3.0 / scale[6]  # 3 m off in dx; row 1's slot is empty and not judged
    err = latent_probe.errors(rec, obs)
    assert err["ego_y_m"] == pytest.approx(0.5, abs=1e-4) and err["nb0_dx_m"] == pytest.approx(3.0, abs=1e-4)


def test_probe_runs_on_a_wm_check_run(tiny_check, tmp_path, capsys):
    out = tmp_path / "probe.json"
    argv = ["--model", str(tiny_check / "world_model.pt"), "--data", str(tiny_check), "--steps", "5"]
    assert latent_probe.main([*argv, "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["probes"]) == {"own decoder (posterior sample)", *latent_probe.PARTS}
    for row in res["probes"].values():
        assert np.isfinite(row["ego_y_m"]) and row["ego_y_m"] >= 0.0
    assert "| observation |" in capsys.readouterr().out


def test_probe_of_the_observation_learns(tiny_check):
    """More updates of the fresh decoder on the observation itself lower its error: the probe trains."""
    import torch

    eps = wm_check.episodes_from_table(tiny_check / "train.parquet")
    obs = torch.as_tensor(np.concatenate([e["obs"] for e in eps]))
    from wmrmoe_ray.core.networks import symlog

    few = latent_probe.probe(symlog(obs), obs, 2, seed=0)
    many = latent_probe.probe(symlog(obs), obs, 300, seed=0)
    assert many["ego_y_m"] < few["ego_y_m"]


def test_probe_refuses_missing_files(tmp_path, capsys):
    assert latent_probe.main(["--model", str(tmp_path / "none.pt"), "--data", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
