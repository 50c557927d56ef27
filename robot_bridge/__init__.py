"""The UR5 bridge (ur_rtde) that will execute the planner's joint commands on a real robot.

Not implemented yet: it is the subject of a later issue. Nothing here talks to a robot.
"""
