"""needlerig.controller: the procedure's state machine, its journal and crash recovery.

``machine`` declares the procedure as data and runs it around a Phases object;
``journal`` records every step durably and derives where the needle is after a crash.
(``procedure`` with ``closed_loop``/``restore``/``sim_link``, ``rig``, ``daemon`` with
``control_server``/``recovery``, and ``menu`` build on these.)
"""
from needlerig.controller.journal import (AxisState, Journal, JournalContents, JournalCorrupt, JournalError,
                                          RecoveredState, RecoveryDecision, Record, check_against_drives,
                                          config_digest, parse_journal, read_journal, recover)
from needlerig.controller.machine import (GUARDS, MOTION_STATES, REST_STATES, TRANSITIONS, Firing, GuardRefused,
                                          Phases, ProcedureMachine, Refusal, State, StateChange, TransitionSpec,
                                          TriggerError, TriggerOption, to_mermaid)

__all__ = [
    "AxisState", "Journal", "JournalContents", "JournalCorrupt", "JournalError", "RecoveredState",
    "RecoveryDecision", "Record", "check_against_drives", "config_digest", "parse_journal", "read_journal",
    "recover", "GUARDS", "MOTION_STATES", "REST_STATES", "TRANSITIONS", "Firing", "GuardRefused", "Phases",
    "ProcedureMachine", "Refusal", "State", "StateChange", "TransitionSpec", "TriggerError", "TriggerOption",
    "to_mermaid",
]
