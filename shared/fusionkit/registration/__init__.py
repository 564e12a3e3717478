"""Extrinsic registration from skeletons over time (paper, "Extrinsic Registration").

``relative``: the relative-skeleton filter; ``cloud``: a pair's bounded point cloud; ``solve``:
the periodic simplified ICP and the diversity measure; ``pairing``: interpolation to a common
instant and user matching; ``registrar``: the core the registrar service and the evaluator run;
``store``: atomic persistence. The offline evaluation against the simulator's truth is
:mod:`fusionkit.evaluation.registration`.
"""
