"""gatewayd.wiring: the config's sources built and bound as the runtime does it."""
from __future__ import annotations

import pytest

from conftest import CONFIG, FakePort
from gatewayd.errors import ConfigError
from gatewayd.settings import load_settings
from gatewayd.wiring import build_sources


def test_sources_are_built_and_their_inputs_bound_in_order():
    s = load_settings(CONFIG / "arm7.yaml")
    port = FakePort()
    wired = build_sources(s, lambda name: port)
    assert [d.name for d in wired.drivers] == ["drives"]
    assert len(wired.input_names) == 7 and wired.input_names[0].startswith("joint1")
    assert wired.state.groups["joints"].names == [f"joint{i}" for i in range(1, 8)]
    marks: list[tuple[int, float]] = []
    wired.bind(lambda k, t: marks.append((k, t)))
    port.feed(0x183, bytes(8), 5.0)                   # node 3's TPDO1: input 2
    assert marks == [(2, 5.0)]


def test_a_source_that_cannot_be_built_is_refused_at_its_line(tmp_path):
    text = (CONFIG / "arm7.yaml").read_text().replace("limits_urdf: package:robots/arm7.urdf",
                                                      "limits_urdf: /nonexistent/arm7.urdf")
    p = tmp_path / "arm7.yaml"
    p.write_text(text)
    line = next(i for i, l in enumerate(text.splitlines(), 1) if l.strip().startswith("- name: drives"))
    with pytest.raises(ConfigError, match=rf"{p}:{line}: source 'drives' cannot be built"):
        build_sources(load_settings(p), lambda name: FakePort())
