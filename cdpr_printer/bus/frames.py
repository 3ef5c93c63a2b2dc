"""`Frame`: a can.Message that python-can's virtual interface copies cheaply.

The virtual interface deep-copies every frame for every receiver, and `can.Message.__deepcopy__` runs the
whole validating constructor each time; with 9 drives at 250 Hz that copy was a third of a virtual-bus
print's time. A frame we built is valid already, so its copy only duplicates the slots.
"""

from __future__ import annotations

import can

_SLOTS = tuple(s for s in can.Message.__slots__ if s != "__weakref__")


class Frame(can.Message):
    __slots__ = ()

    def __deepcopy__(self, memo) -> Frame:
        new = Frame.__new__(Frame)
        for name in _SLOTS:
            setattr(new, name, getattr(self, name))
        new.data = bytearray(self.data)
        return new
