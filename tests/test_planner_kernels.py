"""The packed imagination kernels plan what the reference (protocol) path plans.

``planner.kernel="reference"`` steps through ``LatentDynamics`` (``img_step``, ``features``,
``predict``) as the planner always did; ``"fused"`` and ``"compiled"`` run the RSSM's packed step
(core/imagination.py). For fixed seeds, weights and inputs the plans, traces and executed actions
must agree to float32 rounding, over several decisions (the memory expert carries each into the
next), with every expert, and with the comfort term and the speed value on and off.
"""

import dataclasses

import pytest
import torch
from torch.nn import functional as F

from wmrmoe_ray.bench.planner import scene
from wmrmoe_ray.core.config import MethodConfig, build_parts
from wmrmoe_ray.core.imagination import PackedRSSM
from wmrmoe_ray.core.planner import PlanResult, plan

# a small RSSM with the cpu preset's structure, at a planning shape with several iterations
SMALL = {
    "world_model": {"deter": 32, "stoch_groups": 4, "stoch_classes": 8, "hidden": 32, "head_hidden": 32},
    "expert": {"hidden": 32, "critic_hidden": 32},
    "router": {"hidden": 16},
    "planner": {"horizon": 6, "candidates": 48, "iterations": 3, "elites": 8, "components": 3},
}


def _setup(preset: str, overrides: dict, batch: int, seed: int = 0):
    cfg = MethodConfig.from_preset(preset, overrides)
    torch.manual_seed(seed)
    parts = build_parts(cfg)
    for m in (parts.world_model, parts.expert, parts.router):
        m.eval()
    obs = scene(batch)
    obs[1:, 2] += 0.1 * torch.arange(1, batch)  # the envs differ
    with torch.no_grad():
        state, _ = parts.world_model.obs_step(
            parts.world_model.initial_state(batch),
            torch.zeros(batch, 2),
            obs,
            torch.ones(batch, dtype=torch.bool),
            generator=torch.Generator().manual_seed(seed + 1),
        )
    return cfg, parts, obs, state


def _decisions(cfg, parts, obs, state, kernel: str, n: int = 3) -> list[PlanResult]:
    pc = dataclasses.replace(cfg.planner, kernel=kernel)
    gen = torch.Generator().manual_seed(7)
    kw = dict(
        generator=gen,
        actor=parts.expert.actor,
        rule=parts.rule,
        router=parts.router,
        lagrange_lambda=0.3,
        critic=parts.expert.values if pc.terminal_value else None,
    )
    out: list[PlanResult] = []
    memory, prev = None, None
    for _ in range(n):
        r = plan(parts.world_model, state, obs, pc, memory=memory, prev_action=prev, **kw)
        out.append(r)
        memory, prev = r.memory, r.action
    return out


def _assert_same(ref: list[PlanResult], new: list[PlanResult]) -> None:
    for a, b in zip(ref, new, strict=True):
        torch.testing.assert_close(b.action, a.action, rtol=1e-4, atol=1e-5)
        for name in a.trace._fields:
            x, y = getattr(a.trace, name), getattr(b.trace, name)
            if x.dtype in (torch.bool, torch.long):
                assert torch.equal(x, y), name
            else:
                torch.testing.assert_close(y, x, rtol=1e-4, atol=1e-4, msg=name)
        # the means refit from the elites carry the traces' float32 rounding (on the cpu preset at
        # d_H 0.23: traces up to 2.5e-5 apart, means up to 1.7e-5): the traces' tolerance
        torch.testing.assert_close(b.memory.gmm.means, a.memory.gmm.means, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("termination_cost", [0.0, 5.0])
def test_packed_step_equals_img_step_and_predict(termination_cost):
    cfg = MethodConfig.from_preset("cpu", {"world_model": {"termination_cost": termination_cost}})
    torch.manual_seed(0)
    wm = build_parts(cfg).world_model.eval()
    R, G, C = 64, cfg.world_model.stoch_groups, cfg.world_model.stoch_classes
    state = {
        "deter": torch.randn(R, cfg.world_model.deter),
        "stoch": F.one_hot(torch.randint(0, C, (R, G)), C).float(),
    }
    kernel = PackedRSSM(wm)
    deter, index, z_in = kernel.start(state, 1)
    g_ref, g_new = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    s = state
    with torch.no_grad():
        for _ in range(8):
            a = torch.rand(R, 2, generator=g_ref) * 2 - 1
            torch.rand(R, 2, generator=g_new)  # keep both streams in step
            s = wm.img_step(s, a, generator=g_ref)
            feat = wm.features(s)
            pred = wm.predict(feat)
            out = kernel.step(deter, z_in, a, g_new)
            deter, index, z_in = out.deter, out.classes, out.z_in
            assert torch.equal(out.classes, s["stoch"].argmax(-1))
            torch.testing.assert_close(out.deter, s["deter"], rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(kernel.features(deter, index), feat, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(out.reward, pred.reward, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(out.cost, pred.cost, rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(out.cont, pred.cont, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    ("preset", "overrides", "batch"),
    [
        ("cpu", {}, 2),  # the cpu preset as it is
        (  # with the known return terms, correlated noise and the top component on
            "cpu",
            {
                "planner": {
                    "comfort_weight": 2.0,
                    "speed_value_steps": 5,
                    "noise_correlation": 0.9,
                    "execute": "top_component",
                    "candidates": 128,
                    "horizon": 10,
                }
            },
            2,
        ),
        ("debug", {}, 3),
        ("debug", {"world_model": {"termination_cost": 5.0}}, 2),  # the cost read-out's floor
        ("debug", {"planner": {"rescore_samples": 4, "rescore_cost": "max"}}, 2),  # the re-scored choice
        ("debug", {"world_model": {"head_layers": 0}, "planner": {"imagine_sample": False}}, 2),
        ("debug", {"world_model": {"head_layers": 2, "unimix": 0.0}, "expert": {"horizon": 3}}, 2),
        ("cpu", dict(SMALL, planner={**SMALL["planner"], "terminal_value": True}), 2),
        (
            "cpu",
            {
                **SMALL,
                "planner": {
                    **SMALL["planner"],
                    "comfort_weight": 0.0,
                    "speed_value_steps": 0,
                    "execute": "best_plan",
                },
            },
            1,
        ),
    ],
)
@pytest.mark.parametrize("kernel", ["fused", "native"])
def test_fused_kernel_plans_what_the_reference_plans(preset, overrides, batch, kernel):
    cfg, parts, obs, state = _setup(preset, overrides, batch)
    ref = _decisions(cfg, parts, obs, state, "reference")
    new = _decisions(cfg, parts, obs, state, kernel)
    _assert_same(ref, new)
    # the comparison can fail: another seed's plans differ from these
    other = _decisions(cfg, parts, obs, state.copy() | {"deter": state["deter"] + 0.5}, "fused")
    assert not all(torch.equal(a.trace.plan, b.trace.plan) for a, b in zip(ref, other, strict=True))


def test_compiled_kernel_plans_what_the_eager_kernel_plans():
    cfg, parts, obs, state = _setup("cpu", SMALL, 2)
    ref = _decisions(cfg, parts, obs, state, "reference")
    compiled = _decisions(cfg, parts, obs, state, "compiled")
    _assert_same(ref, compiled)


def test_kernel_setting_is_validated():
    with pytest.raises(Exception, match=r"planner\.kernel"):
        MethodConfig.from_preset("debug", {"planner": {"kernel": "fast"}})


def _native_or_skip() -> None:
    from wmrmoe_ray.core.native_step import NativeUnavailable, native_lib

    try:
        native_lib()
    except NativeUnavailable as exc:
        pytest.skip(f"the C step is not available here: {exc}")


@pytest.mark.parametrize("sample", [True, False])
def test_native_step_computes_the_fused_step(sample):
    """The C step's every output against the eager fused step's, on the cpu preset's model."""
    _native_or_skip()
    cfg = MethodConfig.from_preset("cpu")
    torch.manual_seed(0)
    wm = build_parts(cfg).world_model.eval()
    with torch.no_grad():
        for p in wm.parameters():  # away from the initialisation's zeros and ones
            p.add_(0.05 * torch.randn_like(p))
    R, G, C = 300, cfg.world_model.stoch_groups, cfg.world_model.stoch_classes
    state = {
        "deter": torch.randn(R, cfg.world_model.deter),
        "stoch": F.one_hot(torch.randint(0, C, (R, G)), C).float(),
    }
    fused, native = PackedRSSM(wm), PackedRSSM(wm, native=True)
    assert native.native and not fused.native
    deter, _, z_in = fused.start(state, 1)
    with torch.no_grad():
        for k in range(4):
            a = torch.rand(R, 2, generator=torch.Generator().manual_seed(k)) * 2 - 1
            ref = fused.step(deter, z_in, a, torch.Generator().manual_seed(10 + k), sample)
            out = native.step(deter, z_in, a, torch.Generator().manual_seed(10 + k), sample)
            assert torch.equal(out.classes, ref.classes)
            for name in ("deter", "z_in", "reward", "cost", "cont"):
                torch.testing.assert_close(
                    getattr(out, name), getattr(ref, name), rtol=1e-5, atol=2e-5, msg=name
                )
            deter, z_in = ref.deter, ref.z_in
    # the comparison can fail: other inputs give other outputs
    other = native.step(deter + 0.5, z_in, a, torch.Generator().manual_seed(0), sample)
    assert not torch.allclose(other.deter, ref.deter, atol=1e-3)


def test_native_kernel_falls_back_to_the_fused_step_where_it_cannot_run(monkeypatch, tmp_path):
    """No C compiler: a warning naming the cause, and the fused step's plans."""
    from wmrmoe_ray.core import imagination, native_step

    native_step._build.cache_clear()
    imagination._warn_once.cache_clear()
    monkeypatch.setenv("WMRMOE_NATIVE_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    try:
        cfg, parts, obs, state = _setup("debug", {}, 2)
        with pytest.warns(UserWarning, match="no C compiler"):
            new = _decisions(cfg, parts, obs, state, "native", n=2)
        _assert_same(_decisions(cfg, parts, obs, state, "fused", n=2), new)
    finally:
        native_step._build.cache_clear()


def test_a_resume_may_change_the_kernel_but_not_the_method():
    """``--resume`` compares the saved method without ``planner.kernel`` (same plans either way)."""
    from wmrmoe_ray.core.config import without_execution_keys

    native = MethodConfig.from_preset("cpu").to_dict()
    fused = MethodConfig.from_preset("cpu", {"planner": {"kernel": "fused"}}).to_dict()
    other = MethodConfig.from_preset("cpu", {"planner": {"kernel": "fused", "candidates": 256}}).to_dict()
    assert native != fused and without_execution_keys(native) == without_execution_keys(fused)
    assert without_execution_keys(other) != without_execution_keys(fused)
    assert fused["planner"]["kernel"] == "fused"  # the comparison does not change what it compares


def test_the_c_step_is_built_once_into_its_cache_and_old_builds_are_removed(monkeypatch, tmp_path):
    from wmrmoe_ray.core import native_step

    _native_or_skip()
    monkeypatch.setenv("WMRMOE_NATIVE_CACHE", str(tmp_path))
    (tmp_path / "step-0000000000000000.so").write_bytes(b"an earlier source's build")
    native_step._build.cache_clear()
    try:
        native_step.native_lib()
        built = sorted(p.name for p in tmp_path.iterdir())
        assert len(built) == 1 and built[0].startswith("step-") and built[0] != "step-0000000000000000.so"
        mtime = (tmp_path / built[0]).stat().st_mtime_ns
        native_step._build.cache_clear()
        native_step.native_lib()  # a second process: loads, does not rebuild
        assert (tmp_path / built[0]).stat().st_mtime_ns == mtime
    finally:
        native_step._build.cache_clear()


def test_an_evaluation_plans_with_the_default_kernel_whatever_the_checkpoint_was_trained_with(tmp_path):
    """The saved ``planner.kernel`` is an execution setting: evaluation takes this version's default
    (unless a policy option names one), and the rest of the saved planner is kept."""
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointBatchPolicy

    from .conftest import write_debug_checkpoint

    env = {"vehicles_count": 6, "duration": 2.0}
    write_debug_checkpoint(tmp_path, 0.0, env, {"planner": {"kernel": "reference", "cost_budget": 0.3}})
    env_cfg = CMDPConfig.from_dict({**env, "density": "medium"})
    loaded = CheckpointBatchPolicy(str(tmp_path), env_cfg, {}).cfg.planner
    assert loaded.kernel == MethodConfig.from_preset("debug").planner.kernel != "reference"
    assert loaded.cost_budget == 0.3  # what the run planned with otherwise stays
    chosen = CheckpointBatchPolicy(str(tmp_path), env_cfg, {"planner": {"kernel": "fused"}}).cfg.planner
    assert chosen.kernel == "fused"
