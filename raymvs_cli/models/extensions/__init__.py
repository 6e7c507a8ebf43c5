"""Parts of the network that are not in the RayMVSNet paper, each behind a ``ModelConfig`` switch:
``photo_search`` (an NCC search along the ray and a learned gate that blends it with the ray
field's depth), ``ray_ncc`` (the NCC of the photos at each ray sample, a point-feature channel)
and ``deep_level`` (a third strided level of the 3D U-Net)."""
