"""Pictures of results: colour maps of depth and error (``colormaps``), a virtual camera that
frames a cloud upright (``camera``) and the point / mesh renderer (``render``)."""
