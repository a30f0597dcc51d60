"""`ppo-nerf bench`: presets side by side (``run``), in child processes (``children``), read back
(``records``), tabulated (``report``) and plotted (``figures``); ``schema`` is the shape of
results.json that all of them share, ``machine`` where it ran."""
