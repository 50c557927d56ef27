"""Obstacles from depth sensors: depth images and point clouds -> points in the world, the
robot's own points removed, reduced to obstacle spheres (``docs/perception.md``).

:mod:`perception.depth` turns images and clouds into world points, :mod:`perception.self_filter`
removes the points on the arm and the tool at the joint state of the capture,
:mod:`perception.spheres` reduces what is left to spheres and :mod:`perception.pipeline`
composes the three with the cell's crop box; :mod:`perception.process` is ``aapf-perception
--from-camera`` / ``--from-points``.
"""
