"""The evaluation wing: every scoring of a core or of the pipeline against the simulator's truth,
and its reports. It sits above the algorithm packages (and may drive the mesh, as the online
evaluation does); nothing below it imports it.

* :mod:`.sim_report` — ``fusionkit sim report``: the simulated Kinect beside the paper's figures.
* :mod:`.errormodel_report` — ``fusionkit train``'s report: the four error models' offsets.
* :mod:`.registration`, :mod:`.registration_report` — ``fusionkit registration eval``.
* :mod:`.baselines` — the comparisons of the fusion evaluation (tracked mean, Caon, Kitsikidis).
* :mod:`.fusion`, :mod:`.fusion_report` — ``fusionkit eval``, beside the paper's Table 1
  (its plots in :mod:`.fusion_plots`, the paper's figures in :mod:`.fusion_paper`).
* :mod:`.online` — ``fusionkit eval --online``: the live mesh (:mod:`.online_live`) against the
  same cores offline, scored alike (:mod:`.online_scoring`).
* :mod:`.markers_eval`, :mod:`.markers_report` — ``fusionkit eval markers`` (options in
  :mod:`.markers_cli`): marker detection (:mod:`.marker_detection`), marker fusion and rigid
  bodies (:mod:`.rigid_study`), marker registration beside skeleton registration.

Ground truth is read here (and in training) only, never by a service.
"""
