"""Synthetic rotating-selfie captures with ground truth (issue 4).

:func:`sunstage.synth.generate.synthesize` writes a capture folder (DESIGN.md format) from a
:class:`sunstage.synth.generate.SynthConfig`; subjects come from
:mod:`sunstage.synth.subject`, skies from :mod:`sunstage.synth.sky`, images from Mitsuba 3
(:mod:`sunstage.synth.mitsuba_render`) or our renderer (:mod:`sunstage.synth.jax_render`).
Nothing is imported or computed at import time.
"""
