"""The one TOML reader: a missing or malformed file is one line naming the file, in the caller's error."""

from __future__ import annotations

import pytest

from pipeline.config import ConfigError, load_config
from robots import RobotError
from robots.model import load_robot_dir
from robots.tomlfile import read_toml


class MyError(ValueError):
    pass


def test_reads_the_table(tmp_path):
    path = tmp_path / "a.toml"
    path.write_text('name = "x"\n[actuator]\nkp = { j = 2.5 }\n')
    assert read_toml(path, MyError) == {"name": "x", "actuator": {"kp": {"j": 2.5}}}
    assert read_toml(str(path), MyError) == read_toml(path, MyError)


def test_missing_file_is_the_callers_error_with_its_words(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(MyError) as info:
        read_toml(path, MyError)
    assert str(info.value) == f"{path}: no such file"
    with pytest.raises(MyError) as info:
        read_toml(path, MyError, missing="no such profiles file")
    assert str(info.value) == f"{path}: no such profiles file"
    assert info.value.__cause__ is None and info.value.__suppress_context__


def test_the_path_is_printed_as_given(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(MyError, match=r"^\./sub/\.\./x\.toml: no such file$"):
        read_toml("./sub/../x.toml", MyError)


def test_bad_toml_names_the_file_and_the_parser_message(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("a = [\n")
    with pytest.raises(MyError) as info:
        read_toml(path, MyError)
    message = str(info.value)
    assert message.startswith(f"{path}: not valid TOML (") and message.endswith(")")
    assert "line" in message or "end of document" in message


def test_robot_metadata_and_configs_keep_their_messages(tmp_path):
    with pytest.raises(RobotError, match=r"robot.toml: missing robot metadata$"):
        load_robot_dir(tmp_path)
    (tmp_path / "robot.toml").write_text("name = \n")
    with pytest.raises(RobotError, match=r"robot.toml: not valid TOML \("):
        load_robot_dir(tmp_path)
    with pytest.raises(ConfigError, match=r"nope.toml: no such config file$"):
        load_config(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text("[x\n")
    with pytest.raises(ConfigError, match=r"bad.toml: not valid TOML \("):
        load_config(tmp_path / "bad.toml")
