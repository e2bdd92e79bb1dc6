"""usdfrac_training: physics-based ground truth (fracture modes), the dataset it feeds, and the evaluation harness.

The data flow, one module per stage:

    shapes     procedural families (and closed .obj meshes) -> Solid in the unit-cube frame
    tetmesh    Solid -> coarse conforming tetrahedral mesh (inside-tests from usdfrac.voxels)
    modes      tet mesh -> scalar fracture modes (L1 jump minimisation, one LP per iteration) and atoms
    impacts    atoms + an impact -> simulated fractures (one fragment label per tet)
    labelling  fractures + usdfrac Voronoi pieces -> ground-truth labellings of the pieces (the paper's "flip")
    dataset    examples on disk: format, deterministic and resumable generation
    evaluate   set-level plausibility / coverage / diversity of any clustering method against physics
"""
__version__ = "0.1.0"

# Bumped whenever a change alters generated data; stored in every example and in the dataset manifest.
GENERATOR_VERSION = "1"
