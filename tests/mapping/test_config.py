"""mapping.config, mapping.cli_args, mapping.errors: the shared loader, argument types and error root."""

from __future__ import annotations

import pydantic
import pytest

from mapping.cli_args import parse_address, parse_seed_range, parse_wxh
from mapping.config import load_yaml_model
from mapping.errors import ConfigError, SylvanError, VehicleError


class Inner(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")
    rate_hz: float = pydantic.Field(10.0, gt=0)


class Outer(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")
    name: str = "x"
    inner: Inner = Inner()
    items: list[Inner] = []


def test_loader_names_file_line_and_field(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("name: a\ninner:\n  rate_hz: -1\nitems:\n  - rate_hz: 2\n  - ratehz: 3\n")
    with pytest.raises(ConfigError) as info:
        load_yaml_model(path, Outer)
    text = str(info.value).splitlines()
    assert f"{path}:3: field inner.rate_hz: Input should be greater than 0 (got -1)" in text
    assert any(line.startswith(f"{path}:6: field items.1.ratehz:") for line in text)


def test_loader_defaults_syntax_and_missing(tmp_path):
    empty = tmp_path / "e.yaml"
    empty.write_text("")
    assert load_yaml_model(empty, Outer) == Outer()
    bad = tmp_path / "b.yaml"
    bad.write_text("name: a\ninner: [1,\n")
    with pytest.raises(ConfigError, match=r"b\.yaml:\d+: not valid YAML"):
        load_yaml_model(bad, Outer)
    with pytest.raises(ConfigError, match="does not exist"):
        load_yaml_model(tmp_path / "none.yaml", Outer)
    listed = tmp_path / "l.yaml"
    listed.write_text("- 1\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_yaml_model(listed, Outer)


@pytest.mark.parametrize("text, value", [("320x240", (320, 240)), ("9X6", (9, 6))])
def test_wxh(text, value):
    assert parse_wxh(text) == value


@pytest.mark.parametrize("text", ["320", "ax3", "0x3", "3x4x5"])
def test_wxh_rejects(text):
    with pytest.raises(ConfigError, match="board"):
        parse_wxh(text, "board")


def test_seed_range():
    assert parse_seed_range("3-5") == [3, 4, 5]
    assert parse_seed_range("1,4") == [1, 4]
    for text in ("5-3", "a", ""):
        with pytest.raises(ConfigError):
            parse_seed_range(text)


def test_address():
    tcp = parse_address("tcp:127.0.0.1:5760", ("tcp", "udp"), "tcp:127.0.0.1:5760")
    assert tcp == ("tcp", "127.0.0.1", 5760)
    assert parse_address("127.0.0.1:8080", ("http",), "127.0.0.1:8080") == ("http", "127.0.0.1", 8080)
    assert parse_address("http://localhost:0", ("http",), "127.0.0.1:8080") == ("http", "localhost", 0)
    for text in ("ftp:h:1", "tcp::1", "tcp:h:70000", "tcp:h"):
        with pytest.raises(ConfigError, match="expected tcp:HOST:PORT"):
            parse_address(text, ("tcp",), "tcp:127.0.0.1:5760")


def test_error_root_carries_origin():
    error = VehicleError("command denied", origin="arm()")
    assert isinstance(error, SylvanError) and isinstance(error, RuntimeError)
    assert str(error) == "command denied [arm()]"
    assert isinstance(ConfigError("x"), ValueError)


def test_opencv_header_is_skipped_and_lines_count_from_the_file(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text("%YAML:1.0\nname: a\ninner:\n  rate_hz: 0\n")
    with pytest.raises(ConfigError, match=rf"{path}:4: field inner\.rate_hz"):
        load_yaml_model(path, Outer)
    path.write_text("%YAML:1.0\nname: [a,\n")
    with pytest.raises(ConfigError) as info:
        load_yaml_model(path, Outer)
    # The same text without the header fails on line 2: with it, one line later, counted from the file's top.
    assert info.value.line == 3 and "expected" in info.value.problem


def test_argument_errors_reach_argparse_with_their_message(capsys):
    import argparse

    parser = argparse.ArgumentParser()
    parser.add_argument("--size", type=parse_wxh)
    parser.add_argument("--listen", type=lambda t: parse_address(t, ("udp",), "127.0.0.1:9002", "udp"))
    assert parser.parse_args(["--listen", "127.0.0.1:9002"]).listen == ("udp", "127.0.0.1", 9002)
    with pytest.raises(SystemExit):
        parser.parse_args(["--size", "wide"])
    assert "size must look like WxH, e.g. 320x240, got 'wide'" in capsys.readouterr().err
