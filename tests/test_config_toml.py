"""config.toml is the complete set of defaults; configuration errors say where, what and why."""

from __future__ import annotations

import re
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from service.__main__ import EX_CONFIG, main
from service.config import Config, load_config

CONFIG_TOML = Path(__file__).resolve().parents[1] / "config.toml"


def model_keys(model: type[BaseModel], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, default) of every leaf field of ``model``, depth first."""
    for name, field in model.model_fields.items():
        annotation = field.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            yield from model_keys(annotation, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", field.get_default(call_default_factory=True)


def toml_leaves(table: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for key, value in table.items():
        if isinstance(value, dict):
            yield from toml_leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def commented_keys(text: str) -> set[str]:
    """Dotted keys shown commented out (``# key = value``) under their [section]."""
    section, found = "", set()
    for line in text.splitlines():
        header = re.match(r"^\[([\w.]+)\]", line)
        if header:
            section = header.group(1) + "."
        commented = re.match(r"^#\s*(\w+)\s*=", line)
        if commented:
            found.add(section + commented.group(1))
    return found


def test_check_config_passes_on_config_toml(capsys: pytest.CaptureFixture[str]) -> None:
    """`sidestep check-config config.toml` accepts the shipped file."""
    assert main(["check-config", str(CONFIG_TOML)]) == 0
    assert "ok" in capsys.readouterr().out


def test_config_toml_is_the_model_defaults() -> None:
    """Every value in config.toml equals the model's default, so the two cannot drift."""
    data = tomllib.loads(CONFIG_TOML.read_text(encoding="utf-8"))
    defaults = dict(toml_leaves(Config().model_dump(mode="json")))
    for key, value in toml_leaves(data):
        assert key in defaults, f"config.toml has {key}, which the model does not know"
        assert value == defaults[key], f"config.toml {key} = {value!r}, default {defaults[key]!r}"
    assert load_config(CONFIG_TOML, environ={}) == Config()


def test_every_key_of_the_model_is_in_config_toml() -> None:
    """Each key appears: set to its default, or commented out where the default is unset."""
    text = CONFIG_TOML.read_text(encoding="utf-8")
    present = dict(toml_leaves(tomllib.loads(text)))
    commented = commented_keys(text)
    for key, default in model_keys(Config):
        if default is None:
            assert key in commented, f"config.toml should show unset {key} as '# {key} = ...'"
        else:
            assert key in present, f"config.toml lacks {key} (default {default!r})"


def test_every_key_in_config_toml_has_a_comment() -> None:
    """A user reading config.toml learns what each key does and its unit."""
    section = ""
    for line in CONFIG_TOML.read_text(encoding="utf-8").splitlines():
        if line.startswith("["):
            section = line
            continue
        if re.match(r"^#?\s*\w+\s*=", line) and not line.startswith("#   "):
            body = line.lstrip("#")
            assert "#" in body, f"{section} {line.strip()!r} has no comment"


def test_environment_overrides_the_file() -> None:
    """SIDESTEP_<SECTION>__<KEY> (nested with __) overrides config.toml, parsed as TOML."""
    cfg = load_config(
        CONFIG_TOML,
        environ={
            "SIDESTEP_VISION__DETECT__K_SIGMA": "5.5",
            "SIDESTEP_HEALTH__PORT": "9091",
            "SIDESTEP_CAMERA__SOURCE": "/dev/video2",  # a bare string
            "SIDESTEP_DECISION__ALLOWED_MODES": '["MISSION"]',
        },
    )
    assert cfg.vision.detect.k_sigma == 5.5
    assert cfg.health.port == 9091
    assert cfg.camera.source == "/dev/video2"
    assert cfg.decision.allowed_modes == ("MISSION",)


def test_a_bad_environment_override_is_reported(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """An override out of range fails check-config with its path, value and reason."""
    monkeypatch.setenv("SIDESTEP_HEALTH__PORT", "99999")
    assert main(["check-config", str(CONFIG_TOML)]) == EX_CONFIG
    err = capsys.readouterr().err
    assert "health.port" in err
    assert "99999" in err
    assert "less than or equal to 65535" in err


# Each configuration error class: (file text or None for a missing file, path, value, reason).
ERRORS = {
    "unknown key": ('[camera]\nsorce = "x"\n', "camera.sorce", "'x'", "unknown key"),
    "wrong type": ('[health]\nport = "eighty"\n', "health.port", "'eighty'", "valid integer"),
    "out of range": (
        "[vision.detect]\nk_sigma = -1.0\n",
        "vision.detect.k_sigma",
        "-1.0",
        "greater than 0",
    ),
    "bad TOML": ("[camera\nwidth = 3\n", "<toml>", "None", "not valid TOML"),
    "missing file": (None, "<file>", "missing.toml", "No such file"),
    "cross-field rule": (
        "[vision.track]\nconfirm_hits = 6\nconfirm_window = 5\n",
        "vision.track",
        "confirm_hits",
        "confirm_hits must not exceed confirm_window",
    ),
}


@pytest.mark.parametrize("command", ["check-config", "run"])
@pytest.mark.parametrize("case", list(ERRORS))
def test_each_error_names_path_value_and_reason(
    case: str, command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """check-config and run both exit 78 and say where, what and why."""
    text, path, value, reason = ERRORS[case]
    file = tmp_path / "missing.toml"
    if text is not None:
        file = tmp_path / "bad.toml"
        file.write_text(text, encoding="utf-8")
    argv = (
        ["check-config", str(file)] if command == "check-config" else ["run", "--config", str(file)]
    )
    assert main(argv) == EX_CONFIG
    err = capsys.readouterr().err
    assert f"  {path}: " in err
    assert value in err
    assert reason in err
