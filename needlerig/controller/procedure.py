"""What each phase of the procedure does with the rig, the camera, vision and the planner.

Interface (for the daemon, ``needlerig ctl``/``menu`` and the demo) -- stable::

    from needlerig.controller.procedure import Procedure
    from needlerig.controller.rig_config import RigConfig, load_rig_config

    proc = Procedure(config,                      # RigConfig (load_rig_config(path))
                     bus=None,                    # injected TmclBus (tests); else opened from config.bus
                     camera=None,                 # injected FrameSource; else opened from config.camera
                     clock=None,                  # Clock for every wait/poll (default MonotonicClock)
                     journal=None,                # injected Journal; else Journal.open(config.journal.path)
                                                  # (no journal when that path is None)
                     sim=None,                    # the SimRig when emulated (align places the needle)
                     out_dir=None,                # where overlays/plots are saved (None: not saved)
                     initial=State.disconnected,  # a restarted daemon passes the recovered state ...
                     fault_reason=None)           # ... and the reason when that is State.fault
    proc.machine            # the ProcedureMachine (its listeners, options(), to_mermaid())
    proc.rig                # the Rig (depth_mm / bevel_deg, stop_all, read_usteps, boot markers)
    proc.status() -> dict   # JSON-able: {"state", "fault_reason", "depth_mm", "bevel_deg" (read from
                            #  the drives, None when the bus is closed), "moving", "target" (number of
                            #  the current/next target or None), "targets_mm", "plan" (dict or None),
                            #  "next_step", "radius_mm", "closed_loop", "measurements" [list of dicts],
                            #  "bus" (BusCounters as dict), "last_error", "phase_times_s"}
    proc.triggers() -> list[str]   # operator triggers allowed now (guards probed)
    proc.trigger(name, **kwargs) -> State
                            # fire one operator trigger; phases that move the needle run until
                            # their completion event (reached/measured), polling the drives through
                            # the clock every config.procedure.poll_s. Raises TriggerError /
                            # GuardRefused (nothing happened); errors during motion end in fault.
    proc.set_targets(targets_mm: list[tuple[float, float]]) -> State   # = trigger("set_targets", ...)
    proc.abort() -> None    # thread-safe, callable while trigger() runs in another thread: stops
                            # both axes at once (MST on each), then the machine goes to stopping;
                            # the running motion wait ends within one poll period.
    proc.add_listener(callback) -> unsubscribe   # callback(StateChange | Refusal), see machine.py
    proc.run_all(progress=None) -> ProcedureReport   # every phase automatically (demo, tests)
    proc.report() -> ProcedureReport               # needlerig.controller.report
    proc.close()            # stop the axes if moving, close bus, camera and journal (idempotent)

Journal: every transition (machine listener), every commanded absolute target (before it is
sent) and every confirmed position, measurements, plans and step progress.
"""
