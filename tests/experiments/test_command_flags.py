"""Every training command refuses a number no run can use as it parses, naming the flag, before any work."""
import argparse

import pytest

from rl_core import driver


def test_check_flags_names_the_flag_and_its_values(capsys):
    p = argparse.ArgumentParser(prog="cmd")
    for bad, message in (({"steps": 0}, "--steps must be at least 1, got 0"),
                         ({"hidden": [64, 0]}, "--hidden must be at least 1, got 64 0"),
                         ({"warmup": float("nan")}, "--warmup must be at least 0, got nan"),
                         ({"lr": 0.0}, "--lr must be a positive number, got 0.0"),
                         ({"lr": float("inf")}, "--lr must be a positive number, got inf"),
                         ({"discount": 1.5}, "--discount must be in [0, 1], got 1.5"),
                         ({"discount": float("nan")}, "--discount must be in [0, 1], got nan")):
        args = argparse.Namespace(**{"steps": 5, "hidden": [64, 64], "warmup": 0, "lr": 1e-3, "chunk": None,
                                     "discount": 0.99, **bad})
        with pytest.raises(SystemExit) as e:
            driver.check_flags(p, args, at_least={"steps": 1, "hidden": 1, "warmup": 0, "chunk": 1}, positive=("lr",),
                               within={"discount": (0.0, 1.0)})
        assert e.value.code == 2 and message in capsys.readouterr().err
    # unset (None) flags and values at their minimum pass
    driver.check_flags(p, argparse.Namespace(steps=1, hidden=[1], warmup=0, lr=1e-9, chunk=None, discount=1.0),
                       at_least={"steps": 1, "hidden": 1, "warmup": 0, "chunk": 1}, positive=("lr",),
                       within={"discount": (0.0, 1.0)})


@pytest.mark.parametrize("command, argv, message", [
    ("preferences", ["--env", "point_mass", "--num-envs", "0"], "--num-envs must be at least 1, got 0"),
    ("preferences", ["--env", "point_mass", "--ranking-k", "1"], "--ranking-k must be 0 (pairs) or at least 2"),
    ("goal_classifier", ["--task", "point_mass", "--hidden", "16", "0"], "--hidden must be at least 1, got 16 0"),
    ("goal_compare", ["--task", "point_mass", "--chunks", "0"], "--chunks must be at least 1, got 0"),
    ("train_sac", ["--env", "point_mass", "--lr", "nan"], "--lr must be a positive number, got nan"),
    ("collect", ["--env", "point_mass", "--size", "0"], "--size must be at least 1, got 0"),
    ("rlhf.pipeline", ["--size", "tiny", "--kl-coef", "-0.1"], "--kl-coef must be at least 0, got -0.1"),
    ("rlhf.pipeline", ["--size", "tiny", "--demo-noise", "1.5"], "--demo-noise must be in [0, 1], got 1.5"),
    ("notifications", ["--steps", "0"], "--steps must be at least 1, got 0"),
    ("notifications", ["--discount", "1.5"], "--discount must be in [0, 1], got 1.5"),
])
def test_commands_refuse_impossible_numbers_as_they_parse(command, argv, message, capsys, tmp_path, monkeypatch):
    import importlib
    monkeypatch.chdir(tmp_path)  # any run directory a command made would appear here
    main = importlib.import_module(f"experiments.{command}").main
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


class _Parsed(Exception):
    pass


@pytest.mark.parametrize("command, argv", [
    ("cql", ["--env", "point_mass"]), ("preferences", ["--env", "point_mass"]),
    ("goal_classifier", ["--task", "point_mass"]), ("goal_compare", ["--task", "point_mass"]),
    ("train_sac", ["--env", "point_mass"]), ("collect", ["--env", "point_mass"]),
    ("offline_preferences", ["--env", "point_mass"]), ("rlhf.pipeline", ["--size", "tiny"]),
])
def test_the_kept_defaults_are_what_a_flag_left_unset_parses_to(command, argv, monkeypatch):
    # a resumed run accepts a setting newer than its record only at this default (driver.check_settings), so the
    # default must be the value an unset flag really takes (not, say, a string its type= would convert)
    import importlib
    seen = []

    def check_then_stop(parser, args, **kw):
        checked(parser, args, **kw)
        seen.append(args)
        raise _Parsed
    checked = driver.check_flags
    monkeypatch.setattr(driver, "check_flags", check_then_stop)
    with pytest.raises(_Parsed):
        importlib.import_module(f"experiments.{command}").main(argv)
    args = seen[0]
    defaults = driver.flag_defaults(args)
    given = {a.lstrip("-").replace("-", "_") for a in argv if a.startswith("--")}
    assert set(defaults) == set(vars(args)) - {"_flag_defaults"}
    # a default of None that the command resolves after parsing (cql's --actor-lr by algorithm) stays None: such a
    # setting newer than a run's record is refused whatever its value, as before defaults were kept
    assert {k: v for k, v in vars(args).items() if k in defaults and k not in given and defaults[k] is not None} == \
        {k: v for k, v in defaults.items() if k not in given and v is not None}
    assert "_flag_defaults" not in driver.command_settings(args)
