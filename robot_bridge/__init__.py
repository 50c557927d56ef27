"""The robot side: the node that runs a robot backend on the wire contract (``node.py``, used
by the sim robot), and the UR5 bridge through ur_rtde (``__main__.py``, ``ur_rtde.py``).

The bridge so far runs only as a dry run: it reads the controller over RTDE and publishes the
measured joint states, and never commands motion (``docs/robot-bridge.md``).
"""
