"""How the planner answers joint states with commands (``loop.answer``), with no network.

A state-triggered service (``loop.trigger = "state"``) answers each joint state with a command.
``"computed"``: the tick that takes the state computes it. ``"prepared"`` (the default): the
previous tick already computed it; the state only has to confirm it
(:meth:`~aapf_service.loop.PlannerLoop.release`: the robot is on the commanded path), so it
goes out at once, and the tick that takes the state then prepares the next. With the fields
on the commanded state a tick uses a new measurement only for that check, so the commands are
the same ones; what changes is when they leave, and that each was computed with the inputs of
one period before (a new obstacle set, goal or cancel acts on the command after the one it
arrived with). A state that does not confirm it (the robot off the commanded path: the tick
re-seeds the motion where the robot is) is answered by the tick that takes it, and a second
tick (with nothing new) prepares the next.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from aapf_service.loop import NO_INPUTS, PlannerLoop, TickInputs, TickOutput
from aapf_service.protocol import JointCommand

Send = Callable[[JointCommand], None]


class Answers:
    """Runs a :class:`PlannerLoop`'s ticks and sends the commands that answer the states.

    Args:
        loop: The planner loop.
        prepares: Answer with prepared commands (``LoopParams.prepares``).
    """

    def __init__(self, loop: PlannerLoop, prepares: bool) -> None:
        self.loop = loop
        self.prepares = prepares
        self.prepared: JointCommand | None = None
        """The command the last tick prepared, to answer the next joint state with."""
        self.released = 0
        """States answered with a prepared command."""
        self.computed = 0
        """States (or ticks without one) answered with a command computed after them."""

    def cycle(self, inputs: TickInputs, now: float, send: Send) -> TickOutput:
        """Answer ``inputs.joint_state`` (arrived at ``now`` [s, loop clock]; none: the
        watchdog's tick) through ``send``, and tick. The output's ``state_changed`` says
        whether either tick changed the state."""
        loop = self.loop
        prepared, self.prepared = self.prepared, None
        if prepared is not None:
            released = loop.release(prepared, inputs.joint_state)
            if released is not None:
                send(released)
                self.released += 1
                output = loop.tick(inputs, now)
                self.prepared = output.command
                return output
        output = loop.tick(inputs, now)
        if output.command is None:
            return output
        send(output.command)
        self.computed += 1
        if not self.prepares:
            return output
        ahead = loop.tick(NO_INPUTS, now)
        self.prepared = ahead.command
        if output.state_changed and not ahead.state_changed:
            return dataclasses.replace(ahead, state_changed=True)
        return ahead

    def take_prepared(self) -> JointCommand | None:
        """The prepared command, released as when no state came, for the stop that follows it
        (shutting down); ``None`` if there is none. It is then no longer prepared."""
        prepared, self.prepared = self.prepared, None
        return self.loop.release(prepared, None) if prepared is not None else None
