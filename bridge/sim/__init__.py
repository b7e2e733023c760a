"""The simulated brick: a model of LEGO firmware 1.29 behind the same links as a real one.

The simulator plugs itself into the link layer, as pyserial's URL handlers do: it
registers the ``sim`` / ``sim:NAME`` scheme (link.py) and the ``sim`` pyusb backend
(``usb:NAME?backend=sim``, usb_backend.py). Both are named, not imported, so this costs
no simulator code until a simulated link opens; nothing in the link layer knows them.
"""

from ..link import Option, register, register_usb_backend

PROFILES = ("none", "usb", "bluetooth")  # wire.PROFILES' names (a test keeps them equal)
OPTIONS = (  # a sim: link's ?options (link.SimLink takes them)
    Option("profile", choices=PROFILES),  # its latency model
    Option("seed", int),  # of the latency jitter
    Option("program"),  # .rxe files preloaded into its flash: PATH[,PATH...]
    Option("journal"),  # a file that gets every telegram's arrival (for skew tests)
    Option("color"),  # ports with an NXT 2.0 colour sensor plugged in: PORT[,PORT...]
)
register("sim", f"{__name__}.link:SimLink", first=True,  # the default fleet's: listed first
         options=OPTIONS)
register_usb_backend("sim", f"{__name__}.usb_backend:for_link")
