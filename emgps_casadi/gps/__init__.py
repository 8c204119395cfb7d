"""Guided policy search: the algorithms that alternate local controllers and the global policy (SPEC §8–9).

The three baselines GPS:PI (:mod:`.pigps`), GPS:iLQG (:mod:`.pilqr_gps`) and GPS:MD (:mod:`.mdgps`)
share one loop (:func:`run_gps`) and differ in their C-step; EM-GPS (:func:`run_emgps`) runs EM
from a baseline's local controllers and trains the global policy on EM's (SPEC §9).
"""

from .emgps import EMGPS_ALGORITHMS, EMGPSResult, EMGPSSettings, run_emgps
from .linearize import linearize_policy
from .loop import GPSRecord, GPSResult, dynamics_settings_for, initial_controller, run_gps
from .settings import ALGORITHMS, IDENTIFICATIONS, GPSSettings
from .state import ConditionState, load_states, save_states

__all__ = ["ALGORITHMS", "ConditionState", "EMGPS_ALGORITHMS", "EMGPSResult", "EMGPSSettings", "run_emgps", "GPSRecord", "GPSResult", "GPSSettings", "IDENTIFICATIONS",
           "dynamics_settings_for", "initial_controller", "linearize_policy", "load_states", "run_gps", "save_states"]
