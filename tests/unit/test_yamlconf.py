"""Tests for gatewayd.yamlconf: strict YAML loading with line-accurate errors."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path
from typing import Literal

import pytest
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from gatewayd.yamlconf import (
    ConfigError,
    LineMap,
    LocatedError,
    format_problem,
    load_model,
    load_model_text,
    load_text,
    load_yaml,
)

PROBLEM_RE = re.compile(r"^(?P<file>[^:\n]+):(?P<line>[1-9][0-9]*): (?P<msg>\S.*)$")


# --------------------------------------------------------------------------- models


class Node(BaseModel):
    model_config = ConfigDict(extra="forbid")

    node_id: int = Field(ge=1, le=127)
    name: str = ""


class Source(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: Literal["can", "serial"]
    bus: str
    nodes: list[Node] = []

    @model_validator(mode="after")
    def _unique_ids(self) -> Source:
        seen: set[int] = set()
        for i, node in enumerate(self.nodes):
            if node.node_id in seen:
                raise LocatedError(("nodes", i, "node_id"), f"duplicate node id {node.node_id}")
            seen.add(node.node_id)
        return self


class Gateway(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    rate_hz: float = 100.0
    sources: list[Source] = []

    @field_validator("name")
    @classmethod
    def _no_spaces(cls, v: str) -> str:
        if " " in v:
            raise ValueError("name must not contain spaces")
        return v


GOOD = """\
name: arm7
rate_hz: 250
sources:
  - kind: can
    bus: can0
    nodes:
      - node_id: 1
        name: shoulder
      - node_id: 2
      - {node_id: 3, name: wrist}
  - kind: serial
    bus: /dev/ttyUSB0
"""


def problems(text: str, model: type[BaseModel] = Gateway, name: str = "arm7.yaml") -> list[str]:
    with pytest.raises(ConfigError) as excinfo:
        load_model_text(textwrap.dedent(text), name, model)
    err = excinfo.value
    assert str(err) == "\n".join(err.problems)
    for p in err.problems:
        assert PROBLEM_RE.match(p), p
    return err.problems


def line_of(problem: str) -> int:
    m = PROBLEM_RE.match(problem)
    assert m, problem
    return int(m.group("line"))


# --------------------------------------------------------------------------- happy path


def test_good_config_loads() -> None:
    cfg = load_model_text(GOOD, "arm7.yaml", Gateway)
    assert cfg.name == "arm7"
    assert [n.node_id for n in cfg.sources[0].nodes] == [1, 2, 3]
    assert cfg.sources[1].bus == "/dev/ttyUSB0"


def test_line_map_keys_and_items() -> None:
    data, lines = load_text(GOOD, "arm7.yaml")
    assert isinstance(lines, LineMap)
    assert data["sources"][0]["nodes"][2]["name"] == "wrist"
    assert lines[("name",)] == 1
    assert lines[("sources",)] == 3
    assert lines[("sources", 0)] == 4
    assert lines[("sources", 0, "nodes")] == 6
    assert lines[("sources", 0, "nodes", 1)] == 9
    assert lines[("sources", 0, "nodes", 1, "node_id")] == 9
    assert lines[("sources", 0, "nodes", 2, "name")] == 10
    assert lines[("sources", 1, "bus")] == 12


def test_line_for_longest_prefix() -> None:
    _, lines = load_text(GOOD, "arm7.yaml")
    assert lines.line_for(()) == 1
    assert lines.line_for(("sources", 0, "nodes", 0, "missing")) == 7
    assert lines.line_for(("sources", 1, "nodes")) == 11
    assert lines.line_for(("nope", "deeper")) == 1


def test_load_model_from_file(tmp_path: Path) -> None:
    path = tmp_path / "arm7.yaml"
    path.write_text(GOOD)
    assert load_model(path, Gateway).rate_hz == 250.0
    data, lines = load_yaml(str(path))
    assert data["name"] == "arm7" and lines[("rate_hz",)] == 2


def test_context_is_passed_to_validators() -> None:
    class Ctx(BaseModel):
        limit: int

        @field_validator("limit")
        @classmethod
        def _check(cls, v: int, info) -> int:  # type: ignore[no-untyped-def]
            if v > info.context["max"]:
                raise ValueError(f"limit above {info.context['max']}")
            return v

    assert load_model_text("limit: 3\n", "c.yaml", Ctx, context={"max": 5}).limit == 3
    with pytest.raises(ConfigError) as excinfo:
        load_model_text("\n\nlimit: 9\n", "c.yaml", Ctx, context={"max": 5})
    assert excinfo.value.problems == ["c.yaml:3: limit: Value error, limit above 5"]


# --------------------------------------------------------------------------- validation errors


def test_wrong_type_in_list_of_mappings() -> None:
    text = GOOD.replace("      - node_id: 2\n", "      - node_id: 200\n")
    assert problems(text) == [
        "arm7.yaml:9: sources[0].nodes[1].node_id: Input should be less than or equal to 127"
    ]
    text = GOOD.replace("{node_id: 3,", "{node_id: three,")
    (p,) = problems(text)
    assert p.startswith("arm7.yaml:10: sources[0].nodes[2].node_id: Input should be a valid integer")


def test_unknown_key_at_its_own_line() -> None:
    text = GOOD.replace("        name: shoulder\n", "        name: shoulder\n        gain: 3\n")
    assert problems(text) == ["arm7.yaml:9: sources[0].nodes[0]: unknown key 'gain'"]
    assert problems("name: x\n\ncolour: red\n") == ["arm7.yaml:3: unknown key 'colour'"]


def test_missing_key_at_parent_line() -> None:
    text = GOOD.replace("    bus: /dev/ttyUSB0\n", "    baud: 115200\n")
    assert problems(text) == [
        "arm7.yaml:11: sources[1]: missing required key 'bus'",
        "arm7.yaml:12: sources[1]: unknown key 'baud'",
    ]
    assert problems("\n# no name\nrate_hz: 5\n") == ["arm7.yaml:1: missing required key 'name'"]


def test_field_validator_value_error_line() -> None:
    (p,) = problems(GOOD.replace("name: arm7", "name: arm 7"))
    assert p == "arm7.yaml:1: name: Value error, name must not contain spaces"


def test_located_error_maps_to_sub_location() -> None:
    text = GOOD.replace("{node_id: 3,", "{node_id: 1,")
    assert problems(text) == ["arm7.yaml:10: sources[0].nodes[2].node_id: duplicate node id 1"]


def test_plain_model_validator_error_points_at_model() -> None:
    class Pair(BaseModel):
        model_config = ConfigDict(extra="forbid")
        lo: int
        hi: int

        @model_validator(mode="after")
        def _order(self) -> Pair:
            if self.lo > self.hi:
                raise ValueError("lo must not exceed hi")
            return self

    class Top(BaseModel):
        model_config = ConfigDict(extra="forbid")
        pairs: list[Pair]

    text = "pairs:\n  - {lo: 1, hi: 2}\n  - lo: 5\n    hi: 2\n"
    assert problems(text, Top) == ["arm7.yaml:3: pairs[1]: Value error, lo must not exceed hi"]


def test_several_problems_sorted_by_line() -> None:
    text = """\
        name: arm7
        sources:
          - kind: can
            bus: can0
            nodes:
              - node_id: 0
              - node_id: 5
                extra: 1
          - kind: usb
            bus: x
        rate_hz: fast
        """
    ps = problems(text)
    assert [line_of(p) for p in ps] == [6, 8, 9, 11]
    assert ps[0] == (
        "arm7.yaml:6: sources[0].nodes[0].node_id: Input should be greater than or equal to 1"
    )
    assert ps[1] == "arm7.yaml:8: sources[0].nodes[1]: unknown key 'extra'"
    assert ps[2].startswith("arm7.yaml:9: sources[1].kind: Input should be 'can' or 'serial'")
    assert ps[3].startswith("arm7.yaml:11: rate_hz: Input should be a valid number")


def test_problem_format() -> None:
    assert format_problem("a/b.yaml", 7, "boom") == "a/b.yaml:7: boom"
    err = ConfigError(["f.yaml:1: one", "f.yaml:2: two"])
    assert err.problems == ["f.yaml:1: one", "f.yaml:2: two"]
    assert str(err) == "f.yaml:1: one\nf.yaml:2: two"
    (p,) = problems("name: [1]\n", name="cfg/dir/x.yaml")
    m = PROBLEM_RE.match(p)
    assert m and m.group("file") == "cfg/dir/x.yaml" and m.group("line") == "1"
    assert m.group("msg") == "name: Input should be a valid string"


# --------------------------------------------------------------------------- YAML-level errors


def test_duplicate_key_top_level() -> None:
    assert problems("name: a\nrate_hz: 1\nname: b\n") == [
        "arm7.yaml:3: duplicate key 'name' (first defined at line 1)"
    ]


def test_duplicate_key_nested() -> None:
    text = GOOD.replace("{node_id: 3, name: wrist}", "{node_id: 3, name: wrist, node_id: 4}")
    text = text.replace("    bus: /dev/ttyUSB0\n", "    bus: /dev/ttyUSB0\n    kind: can\n")
    with pytest.raises(ConfigError) as excinfo:
        load_text(text, "arm7.yaml")
    assert excinfo.value.problems == [
        "arm7.yaml:10: duplicate key 'node_id' (first defined at line 10)",
        "arm7.yaml:13: duplicate key 'kind' (first defined at line 11)",
    ]


def test_merge_keys_may_override_without_duplicate_error() -> None:
    data, lines = load_text("base: &b {a: 1, b: 2}\nd:\n  <<: *b\n  b: 3\n", "m.yaml")
    assert data["d"] == {"a": 1, "b": 3}
    assert lines[("d", "b")] == 4


def test_yaml_syntax_error_line() -> None:
    (p,) = problems("name: arm7\nsources:\n  - kind: can\n   bus: can0\n")
    assert line_of(p) == 4 and "invalid YAML" in p
    (p,) = problems("name: arm7\nrate_hz: [1, 2\nsources: []\n")
    assert line_of(p) == 3 and "invalid YAML" in p


def test_unsafe_and_unknown_tags_refused() -> None:
    for text in ("name: !!python/object/apply:os.system [ls]\n", "\nname: !custom x\n"):
        (p,) = problems(text)
        assert "constructor for the tag" in p
    assert line_of(problems("\nname: !custom x\n")[0]) == 2


def test_non_mapping_top_level() -> None:
    assert problems("- a\n- b\n") == ["arm7.yaml:1: top level must be a mapping, got a sequence"]
    assert problems("just a string\n") == ["arm7.yaml:1: top level must be a mapping, got a str"]


def test_empty_and_missing_file(tmp_path: Path) -> None:
    empty = tmp_path / "empty.yaml"
    empty.write_text("# only a comment\n")
    with pytest.raises(ConfigError) as excinfo:
        load_model(empty, Gateway)
    assert excinfo.value.problems == [f"{empty}:1: file is empty"]
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError) as excinfo:
        load_model(str(missing), Gateway)
    assert excinfo.value.problems == [f"{missing}:1: file not found"]


# --------------------------------------------------------------------------- speed


def test_large_config_loads_and_keeps_lines(tmp_path: Path) -> None:
    lines = ["name: big", "sources:"]
    while len(lines) < 300:
        i = len(lines)
        lines += ["  - kind: can", f"    bus: can{i}", "    nodes:"]
        lines += [f"      - node_id: {k}\n        name: n{k}" for k in range(1, 21)]
    path = tmp_path / "big.yaml"
    path.write_text("\n".join(lines) + "\n")
    cfg = load_model(path, Gateway)
    assert len(cfg.sources) >= 6
    # speed is measured in bench/, never asserted here; the line map must still be complete
    _, lines_map = load_yaml(path)
    assert lines_map.line_for(("sources", 5, "nodes", 19, "name")) > 250
