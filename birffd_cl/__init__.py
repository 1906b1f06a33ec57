"""birffd_cl: birational free-form deformations of 3D volumes."""
