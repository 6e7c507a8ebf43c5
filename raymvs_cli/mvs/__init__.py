"""Multi-view stereo from calibrated views: the stages after SfM.

view_selection   views + sparse points -> ranked source views per view
depth_range      views + sparse points -> each view's depth range
depth            one view's depth map (the per-view stage, cached on disk)
  predictor        RayMVSNet weights bound to the configuration (inference options)
  inference        predict_depth: the network, then the NCC refinement (ncc_refine)
  sparse_rays      the ray stage on a stride of pixels, interpolated in between
  feature_cache    each image's 2D features computed once
filtering        geometric consistency of each depth map against its neighbours
fusion           the kept depths -> one coloured point cloud (PLY)
mesh             a cloud -> a Poisson mesh
executors        the per-view tasks in this process; distributed: on a Ray cluster
"""
