"""The PyBullet robot that will stand in for the UR5 bridge on the same topics.

Not implemented yet: it is the subject of a later issue.
"""
