"""Each flag means one thing: the old spellings (``--set`` everywhere, ``--seed`` in ``eval``) are
refused while parsing (exit 2, before any Ray start) with a message naming the new flag."""

import pytest

from wmrmoe_ray.cli.main import main

OUT = ["--out", "/nonexistent/wmrmoe-cli-flags"]  # never created: parsing stops first
CASES = [
    # argv, the old spelling, the new flag
    (["train", "--stop-env-steps", "1", *OUT, "--set", "planner.horizon=4"], "--set", "--method-set"),
    (["eval", "--policy", "idm-mobil", *OUT, "--set", "vehicles_count=6"], "--set", "--env-set"),
    (["eval", "--policy", "idm-mobil", *OUT, "--set=vehicles_count=6"], "--set", "--env-set"),
    (["eval", "--policy", "idm-mobil", *OUT, "--seed", "1"], "--seed", "--seed-bank"),
    (["tune", "tune_configs/seeds.yaml", *OUT, "--set", "budget.eval_episodes=1"], "--set", "--spec-set"),
    (["wm-check", *OUT, "--set", "deter=8"], "--set", "--method-set"),
    (["bench", "planner", "--preset", "debug", "--set", "planner.candidates=8"], "--set", "--method-set"),
]


@pytest.mark.parametrize("argv, old, new", CASES, ids=lambda x: " ".join(x) if isinstance(x, list) else x)
def test_an_old_spelling_is_refused_naming_the_new_flag(argv, old, new, capsys):
    import ray

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    command = " ".join(argv[:2] if argv[0] == "bench" else argv[:1])
    assert f"wmrmoe {command}: error: {old} is now {new} (" in err, err
    assert not ray.is_initialized()


def test_the_old_spelling_is_refused_even_without_the_required_arguments(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--set", "vehicles_count=6"])
    assert exc.value.code == 2
    assert "--set is now --env-set (env config overrides KEY=VALUE)" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, new, hidden",
    [
        (["train"], "--method-set", "--set"),
        (["eval"], "--env-set", "--set"),
        (["eval"], "--seed-bank", "--seed "),
        (["tune"], "--spec-set", "--set"),
        (["wm-check"], "--method-set", "--set"),
        (["bench", "planner"], "--method-set", "--set"),
    ],
)
def test_help_shows_the_new_flag_and_hides_the_old_one(argv, new, hidden, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert new in out
    assert hidden not in out


def test_the_new_flags_reach_the_same_settings():
    from wmrmoe_ray.cli.main import build_parser
    from wmrmoe_ray.offline import wm_check

    p = build_parser()
    train = p.parse_args(["train", "--stop-env-steps", "1", *OUT, "--method-set", "a=1", "--seed", "3"])
    assert train.method_set == ["a=1"] and train.seed == 3  # --seed stays train's training seed
    ev = p.parse_args(["eval", "--policy", "idm-mobil", *OUT, "--env-set", "b=2", "--seed-bank", "4"])
    assert ev.env_set == ["b=2"] and ev.seed == 4
    assert p.parse_args(["eval", "--policy", "idm-mobil", *OUT]).seed == 0
    tune = p.parse_args(["tune", "f.yaml", "--spec-set", "c=3"])
    assert tune.spec_set == ["c=3"]
    assert wm_check.build_parser().parse_args([*OUT, "--method-set", "deter=8"]).method_set == ["deter=8"]


def test_the_new_flags_name_themselves_in_their_errors(capsys):
    from wmrmoe_ray.bench import planner

    assert planner.main(["--preset", "debug", "--method-set", "planner.candidatez=3"]) == 2
    assert main(["eval", "--policy", "idm-mobil", *OUT, "--seed-bank", "-1"]) == 2
    assert main(["eval", "--policy", "idm-mobil", *OUT, "--env-set", "novalue"]) == 2
    err = capsys.readouterr().err
    assert "--seed-bank -1: evaluation seed banks are" in err
    assert "--env-set 'novalue' must look like KEY=VALUE" in err
