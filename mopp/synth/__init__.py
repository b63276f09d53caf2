"""The synthetic town: MOPP's embedded default dataset, rendered as a KITTI odometry stereo sequence.

Modules: ``route`` (built-in drives: "default" round two blocks, "short" once round one block for tests,
"long" over a minute of driving; KITTI poses as a route), ``town`` (streets, buildings, parked vehicles),
``textures`` (procedural imagery), ``vehicles`` (3-D car and truck models), ``render`` (the renderer),
``writer`` (KITTI layout + cache), ``cli`` (``mopp synth``), ``truth`` (ground-truth counts per edge).
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "SynthParams": "mopp.synth.writer",
    "SynthResult": "mopp.synth.writer",
    "SynthError": "mopp.synth.writer",
    "render_sequence": "mopp.synth.writer",
    "named_route": "mopp.synth.route",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
