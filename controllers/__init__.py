"""tiltup controllers: LQR and gain schedule, MPC, the tilt-up law, estimators, supervisor, firmware export."""
