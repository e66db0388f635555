"""Buffer files (docs/format.md §1) from other renderers' output.

No renderer writes what KPCN reads: the diffuse/specular split with the variance of every layer's
pixel mean. `sources` reads one render of Blender Cycles, of Mitsuba 3's `aov` integrator or of any
renderer described by a channel map, as the six layers of one render; `convert` turns K >= 2
renders of the same frame with different seeds into one buffer file (each layer the mean of the K,
each variance that of the mean, from their spread) and is the command:

    python -m converters.convert --from=cycles --output=OUT.exr R1.exr R2.exr R3.exr R4.exr
"""
