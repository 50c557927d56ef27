"""Command-line tools: send a goal, cancel it, watch the status.

Run them as ``aapf-goal``, ``aapf-cancel``, ``aapf-status`` or ``python -m aapf_service.tools``.
"""
