"""sunstage: relightable 3D faces from a selfie video filmed in sunlight.

The pipeline is a chain of stages on frozen, typed records (see ``DESIGN.md``):
capture -> coarse fit -> photometric fit -> applications and evaluation.
"""

__version__ = "0.1.0"
