"""Stream declarations (plugin API): what a driver or estimator publishes besides the core's
streams, named by schema, never by codec object.

A plugin returns ``{name: StreamSpec(schema, **codec_options)}`` from ``Driver.streams()`` or
``Estimator.extra_streams()``; the publisher builds the codec (``gatewayd.codec.codec_for``) and
puts, every cycle, the keyword arguments the plugin hands it (``stream_values`` /
``EstimatorOutput.extra["streams"]``) on ``<prefix>/<name>``. So a plugin never imports the
codec, and one wire format has one home.
"""
from __future__ import annotations

from typing import Any

#: schemas a plugin may declare (gatewayd.codec has one codec per schema; docs/topics.md)
SCHEMAS = ("joints", "pressures", "peaks", "shape", "wrench", "contact")


class StreamSpec:
    """A declared stream: its schema (``"peaks"``, ``"shape"``, …) and the codec's options
    (e.g. ``StreamSpec("shape", n=21)`` for 21 arc-length samples)."""

    __slots__ = ("schema", "options")

    def __init__(self, schema: str, **options: Any):
        if schema not in SCHEMAS:
            raise ValueError(f"unknown stream schema {schema!r} (have: {', '.join(SCHEMAS)})")
        self.schema = schema
        self.options = dict(options)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, StreamSpec) and (self.schema, self.options) == (other.schema, other.options)

    def __hash__(self) -> int:
        return hash((self.schema, tuple(sorted(self.options.items()))))

    def __repr__(self) -> str:
        opts = "".join(f", {k}={v!r}" for k, v in self.options.items())
        return f"StreamSpec({self.schema!r}{opts})"
