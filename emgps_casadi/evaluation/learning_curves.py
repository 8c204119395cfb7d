"""Learning curves of a GPS or EM-GPS run; they live with the GPS stage (:mod:`emgps_casadi.gps.learning_curves`)."""

from ..gps.learning_curves import emgps_rows, plot_gps_history

__all__ = ["emgps_rows", "plot_gps_history"]
