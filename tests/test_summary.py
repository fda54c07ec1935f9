import numpy as np
import pytest

from wmrmoe_ray.report.summary import markdown_table, summarise


def records():
    rng = np.random.default_rng(0)
    out = []
    for level in ("high", "low"):
        for i in range(5):
            out.append(
                {
                    "density_level": level,
                    "return": float(rng.normal(100, 10)),
                    "cost": float(rng.uniform(0, 5)),
                    "success": i != 0 or level == "low",
                    "crashed": i == 0 and level == "high",
                    "offroad": False,
                    "mean_speed": float(rng.uniform(20, 30)),
                    "distance": float(rng.uniform(400, 600)),
                    "density_measured": 12.0 * (0.5 if level == "low" else 1.5) + i * 0.1,
                    "density_rho0": 12.0,
                }
            )
    return out


def test_summary_matches_a_direct_computation():
    recs = records()
    s = summarise(recs)
    assert list(s) == ["low", "high"]  # paper order
    high = [r for r in recs if r["density_level"] == "high"]
    assert s["high"]["AER"]["mean"] == pytest.approx(np.mean([r["return"] for r in high]))
    assert s["high"]["AEC"]["std"] == pytest.approx(np.std([r["cost"] for r in high]))
    assert s["high"]["SR"]["mean"] == pytest.approx(80.0)
    assert s["low"]["SR"] == {"mean": 100.0, "std": 0.0}
    assert s["high"]["episodes"] == 5 and s["high"]["crashes"] == 1
    assert s["low"]["density_measured"]["ratio_to_rho0"] == pytest.approx((6.0 + 0.2) / 12.0)


def test_markdown_has_the_paper_layout():
    md = markdown_table(summarise(records()), "idm-mobil")
    assert "| Algorithm | low SR (%) | low AER | low AEC | high SR (%) |" in md
    assert "| idm-mobil | 100.0 ± 0.0 |" in md
