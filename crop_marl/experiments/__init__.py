"""The experiment layer: sweep specs and sweeps, reading runs, the paper's claims, report, bench."""
