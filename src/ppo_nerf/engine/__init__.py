"""Training: the loop (``trainer``), its optimiser and schedule (``optim``), the rays it draws
(``pixels``), validation (``validation``) and what it logs (``run_log``)."""
