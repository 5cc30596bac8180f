"""What every page blueprint of the review app shares: rendering a template for the signed-in reviewer."""

from __future__ import annotations

from flask import g, render_template


def page(template: str, **context) -> str:
    """A template of ``templates/`` rendered with the signed-in reviewer's ``user`` and ``csrf``."""
    return render_template(template, user=g.get("user"), csrf=g.get("csrf"), **context)
