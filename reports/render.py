"""Render ``index.html``: one self-contained file (plotly's JavaScript inlined, no network request)
that opens from disk.

Templates render with ``StrictUndefined`` (a missing variable is an error, not a blank) and
autoescaping (names come from users' configs and profile files). Data for scripts is embedded as
JSON in ``<script type="application/json">`` with ``<``, ``>`` and ``&`` escaped, so no value can
close the script element.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jinja2
import markupsafe
import plotly.io
import plotly.offline

TEMPLATES = Path(__file__).resolve().parent / "templates"


def environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(TEMPLATES),
        autoescape=jinja2.select_autoescape(["html", "j2"], default=True),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["num"] = format_number
    env.filters["pct"] = lambda x: "n/a" if x is None or not math.isfinite(x) else f"{x:.0%}"
    env.filters["script_json"] = script_json
    return env


def format_number(x, digits: int = 3, signed: bool = False) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:+.{digits}f}" if signed else f"{x:.{digits}f}"


def script_json(value) -> markupsafe.Markup:
    """JSON safe inside a <script> element (the escaping of Jinja's tojson), marked safe so that
    autoescaping does not turn it into HTML entities, which a script element would not decode."""
    text = value if isinstance(value, str) else json.dumps(value, allow_nan=False, default=str)
    for char, escape in (("<", "\\u003c"), (">", "\\u003e"), ("&", "\\u0026"), ("'", "\\u0027")):
        text = text.replace(char, escape)
    return markupsafe.Markup(text)


def figure_json(fig) -> str:
    return plotly.io.to_json(fig, validate=False, pretty=False)


def render(template: str, **context) -> str:
    return environment().get_template(template).render(plotly_js=plotly.offline.get_plotlyjs(), **context)
