"""``ddhcd identify``: the plant model's parameters fitted to a commissioning's
recordings by simulation error (``fit``), the experiments read and checked
(``experiments``), the emulator's own kernel replayed on what the rig applied
(``replay``), the result as a config file (``rigfile``) and checked against a specimen
(``check``). docs/operations.md, "Bringing up a real rig"."""
