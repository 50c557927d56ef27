"""``aapf-view``: the cell in a web browser, from the wire contract (the ``view`` extra).

- :mod:`~aapf_service.view.feed`: the newest message of every topic, decoded off the callbacks;
- :mod:`~aapf_service.view.arm_meshes`: the UR5's visual meshes and the tool, posed through the
  project's kinematics;
- :mod:`~aapf_service.view.scene3d`: the 3-D scene (viser): arm, obstacles, goal, control
  spheres by clearance, the grasp point's trail;
- :mod:`~aapf_service.view.panel`: the status panel and the goal controls (the only thing the
  view sends: goal requests and cancels on ``{ns}/goal``);
- :mod:`~aapf_service.view.app`: the three composed, refreshed at a rate.
"""
