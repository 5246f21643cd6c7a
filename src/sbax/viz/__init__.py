"""Pictures of a scene and of the method: the ``sbax view`` HTML page and the PNG figures.

:mod:`sbax.viz.scene_data` turns a :class:`~sbax.io.scene.Scene` into what is drawn (camera
centres and frusta, per-point reprojection error, track length, camera clusters);
:mod:`sbax.viz.html` builds the interactive plotly page; :mod:`sbax.viz.figures` the matplotlib
PNGs (top and side views, error histograms, clusterings of the camera graph).
"""
