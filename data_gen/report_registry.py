"""The demo report's section registry: what a section is, and how it joins the report.

A section is a function of the :class:`~data_gen.report_context.ReportContext` that returns
markdown (a string) or a :class:`SectionOutput` (markdown and images); :func:`register_section`
adds it to :data:`SECTIONS`, which :func:`data_gen.report.build_report` runs in ``order``. This
module imports no section: the built-in ones register when :mod:`data_gen.report` is imported,
a user's module when it is (see :mod:`data_gen.report`, "Adding a section").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


@dataclass
class SectionOutput:
    """What a section returns: markdown and images (file name -> ``(H, W, 3)`` array in [0, 1] or uint8)."""

    markdown: str
    images: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class ReportSection:
    """A registered section: ``fn(ctx) -> SectionOutput | str`` under ``## title``."""

    title: str
    fn: Callable
    order: float = 100.0


SECTIONS: list[ReportSection] = []


def register_section(title: str, order: float = 100.0):
    """Decorator: add ``fn(ctx)`` to the report under ``title`` (replacing a section of that title)."""
    def deco(fn):
        SECTIONS[:] = [s for s in SECTIONS if s.title != title]
        SECTIONS.append(ReportSection(title, fn, float(order)))
        return fn
    return deco


__all__ = ["ReportSection", "SectionOutput", "SECTIONS", "register_section"]
