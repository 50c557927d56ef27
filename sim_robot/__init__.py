"""The PyBullet UR5: a separate process that speaks exactly the robot side of the wire contract.

``python -m sim_robot`` (or ``aapf-sim``): the planner cannot tell it from the real bridge. It
also publishes robot-scene contacts on ``{ns}/sim/contacts`` so that tests can prove a motion was
collision-free.
"""
