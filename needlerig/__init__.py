"""needlerig: plan and run steerable flexible-needle insertions to several targets from one port.

Packages, each with one job: ``planner`` (pure geometry), ``protocol`` (TMCL on RS-485),
``vision`` (camera, calibration, needle detection), ``procedure`` (the state machine and its
phases, in-process), ``service`` (the daemon that owns the bus), ``clients`` (ctl and the menu),
``sim_firmware`` (the emulated rig) and ``commands`` (one module per ``needlerig`` subcommand).
"""
__version__ = "0.1.0"
