"""The one loader for Sylvan's YAML files: scenarios, missions, rigs and dataset descriptions.

A file is parsed with PyYAML keeping the line of every key, validated by a pydantic model, and every bad
field is reported on its own line as ``FILE:LINE: field a.b.c: message (got value)``, so a person can go
straight to it. Defaults live in the models.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import pydantic
import yaml

from mapping.errors import ConfigError

Model = TypeVar("Model", bound=pydantic.BaseModel)


def _key_lines(node: yaml.Node, path: tuple = (), lines: dict | None = None) -> dict[tuple, int]:
    """Maps each key path (``("world", "trees", 0)``) of a composed YAML node to its 1-based line."""
    lines = {} if lines is None else lines
    lines[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        for key, value in node.value:
            child = (*path, key.value)
            lines[child] = key.start_mark.line + 1
            _key_lines(value, child, lines)
    elif isinstance(node, yaml.SequenceNode):
        for index, value in enumerate(node.value):
            _key_lines(value, (*path, index), lines)
    return lines


def _line_of(loc: tuple, lines: dict[tuple, int]) -> int | None:
    """The line of the deepest part of ``loc`` that the file holds (a missing field: its parent's)."""
    for end in range(len(loc), -1, -1):
        key = tuple(str(p) if not isinstance(p, int) else p for p in loc[:end])
        if key in lines:
            return lines[key]
    return None


def format_validation_error(
    source: str, error: pydantic.ValidationError, lines: dict[tuple, int] | None = None
) -> str:
    """One line per bad field: ``source[:line]: field a.b.c: message (got value)``.

    Args:
        source: the file (or a name for in-memory data).
        error: pydantic's error.
        lines: key path -> line, when the data came from a file.
    """
    out = []
    for item in error.errors():
        loc = tuple(item["loc"])
        field = ".".join(str(part) for part in loc) or "(top level)"
        line = _line_of(loc, lines) if lines else None
        where = f"{source}:{line}" if line is not None else source
        value = item.get("input")
        got = f" (got {value!r})" if "input" in item and not isinstance(value, dict) else ""
        out.append(f"{where}: field {field}: {item['msg']}{got}")
    return "\n".join(out)


def validate(
    model: type[Model], data: Any, source: str, lines: dict[tuple, int] | None = None,
    error: type[ConfigError] = ConfigError,
) -> Model:
    """Validates a parsed mapping against ``model``.

    Raises:
        ConfigError (or ``error``): the top is not a mapping, or fields are invalid (one line each).
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise error(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except pydantic.ValidationError as invalid:
        raise error(format_validation_error(source, invalid, lines)) from None


def _not_yaml(error: type[ConfigError], path: Path, problem: str, line: int | None) -> ConfigError:
    where = f"{path}:{line}" if line is not None else str(path)
    failure = error(f"{where}: not valid YAML: {problem}")
    failure.line, failure.problem = line, problem
    return failure


def read_yaml(path: str | Path, error: type[ConfigError] = ConfigError) -> tuple[Any, dict[tuple, int]]:
    """Parses a YAML file; returns its data and the 1-based line of every key.

    OpenCV's ``%YAML:1.0`` first line, which PyYAML rejects, is skipped (lines still count from the file's
    first), so calibration files read here too.

    Raises:
        ConfigError (or ``error``): the file is missing or unreadable, or is not YAML; then the error's
            ``line`` (1-based, None where PyYAML does not know it) and ``problem`` (PyYAML's words) say why.
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"{path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as failure:
        raise error(f"{path}: cannot be read: {failure}") from None
    offset = 0
    if text.startswith("%YAML:"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
        offset = 1
    loader = yaml.SafeLoader(text)
    try:  # one parse: the node tree gives the key lines, the same tree the data
        node = loader.get_single_node()
        data = loader.construct_document(node) if node is not None else None
    except yaml.MarkedYAMLError as failure:
        mark = failure.problem_mark
        raise _not_yaml(error, path, str(failure.problem), mark.line + 1 + offset if mark else None) from None
    except yaml.YAMLError as failure:
        raise _not_yaml(error, path, str(failure), None) from None
    finally:
        loader.dispose()
    lines = {key: line + offset for key, line in _key_lines(node).items()} if node is not None else {}
    return data, lines


def load_yaml_model(
    path: str | Path, model: type[Model], error: type[ConfigError] = ConfigError
) -> Model:
    """Reads ``path`` and validates it as ``model`` (an empty file gives the model's defaults).

    Raises:
        ConfigError (or ``error``): naming the file, the line and the field of every problem.
    """
    data, lines = read_yaml(path, error)
    return validate(model, data, str(path), lines, error)
