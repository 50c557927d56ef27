"""Offline experiments with the field planner, no network.

Run them with ``python -m aapf_service.experiments``.
"""
