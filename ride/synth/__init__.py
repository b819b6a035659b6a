"""Procedural synthetic indoor worlds made of Gaussians: a textured room with furniture, a
smooth robot route, moving objects, a map degraded on purpose and sensor effects.

Quick start::

    from ride.synth import generate_sequence, synth_map
    out = generate_sequence(0, "/tmp/synth0")          # TUM sequence + map.ply + synth.json
    gmap, T_cw = synth_map(0, 100_000)                  # static world and a typical camera
"""

from ride.synth.generate import SynthConfig, build_scene, generate_sequence, render_frame
from ride.synth.world import build_world, synth_map

__all__ = ["SynthConfig", "build_scene", "build_world", "generate_sequence", "render_frame", "synth_map"]
