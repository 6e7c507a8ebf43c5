"""RayMVSNet as the paper describes it (Xi et al., CVPR 2022, section 3), and apart from it, in
``extensions/``, what raymvs adds (the photometric search and its gate, the NCC point feature,
the 3D U-Net's third level), each switched on by a ``ModelConfig`` field."""
