"""Config parsing: overrides keep types; typos and bad values give one-line errors."""
import pytest

from envs import cli


@pytest.fixture
def cfg_file(tmp_path):
    p = tmp_path / "c.py"
    p.write_text(
        "import ml_collections\n"
        "from envs.cli import check_range\n"
        "def get_config():\n"
        "    c = ml_collections.ConfigDict()\n"
        "    c.num_steps = 10; c.lr = 1e-3; c.name = 'a'; c.flag = False; c.views = (1, 3)\n"
        "    c.model = ml_collections.ConfigDict({'width': 8})\n"
        "    return c\n"
        "def validate(c):\n"
        "    check_range('num_steps', c.num_steps, 1)\n")
    return str(p)


def test_overrides_keep_types(cfg_file):
    cfg, extra = cli.parse_args(["--config", cfg_file, "--config.num_steps=5", "--config.lr", "0.5",
                                 "--config.flag=true", "--config.views=(3,)", "--config.model.width=4",
                                 "--out", "/x"], extra={"out": None})
    assert cfg.num_steps == 5 and cfg.lr == 0.5 and cfg.flag is True
    assert cfg.views == (3,) and cfg.model.width == 4 and extra["out"] == "/x"


def test_unknown_key_lists_close_matches(cfg_file):
    with pytest.raises(cli.ConfigError, match="did you mean num_steps"):
        cli.parse_args(["--config", cfg_file, "--config.num_stesp=3"])


def test_wrong_type_and_range(cfg_file):
    with pytest.raises(cli.ConfigError, match="expected an integer"):
        cli.parse_args(["--config", cfg_file, "--config.num_steps=abc"])
    with pytest.raises(cli.ConfigError, match="out of range"):
        cli.parse_args(["--config", cfg_file, "--config.num_steps=0"])


def test_unknown_flag_and_missing_file(cfg_file):
    with pytest.raises(cli.ConfigError, match="unknown flag --outt; did you mean --out"):
        cli.parse_args(["--config", cfg_file, "--outt", "x"], extra={"out": None})
    with pytest.raises(cli.ConfigError, match="not found"):
        cli.parse_args(["--config", "/nonexistent.py"])


def test_help_prints_the_cli_usage_and_exits_0():
    """`--help` / `-h` on every entry point print its module docstring (the usage) and exit 0,
    without parsing the rest (a real subprocess: `python -m` makes the module `__main__`)."""
    import subprocess
    import sys
    for mod, words in (("experiments.train", "python -m experiments.train --config"),
                       ("experiments.evaluate", "--checkpoint"), ("envs.generate", "--out DIR"),
                       ("experiments.reproduce", "--stages")):
        for flag in ("--help", "-h"):
            p = subprocess.run([sys.executable, "-m", mod, "--bogus", flag], capture_output=True, text=True,
                               timeout=300)
            assert p.returncode == 0, (mod, flag, p.stderr[-500:])
            assert words in p.stdout, (mod, flag, p.stdout[:300])
    called = []
    with pytest.raises(SystemExit) as e:
        cli.run_main(called.append, ["--config", "x.py", "-h"])
    assert e.value.code == 0 and not called
