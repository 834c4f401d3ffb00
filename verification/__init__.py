"""tiltup verification: the firmware-rate closed loop, Monte Carlo campaigns, reports and the CLI."""
