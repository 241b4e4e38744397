"""The long studies beside the report: the data-efficiency summary of a sweep (:mod:`.data_efficiency`), trajectory
logs (:mod:`.logs`), several barriers (:mod:`.obstacles`), Σ- vs Δ-mode on replicates (:mod:`.replicates`) and the
band over data seeds (:mod:`.band_seeds`); each runs as ``python -m reports.studies.NAME``."""
