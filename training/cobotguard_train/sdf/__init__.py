"""The learned SDF's training pipeline (``cobotguard train sdf``): ``collect`` renders the sim's camera over random
obstacle scenes and labels the hull perception's clusters with the analytic signed distance; ``train`` fits
``cobotguard.learn.sdf.RedSdfNet`` to them and scores it against the clusters' convex hulls; ``evaluate``
(``cobotguard train sdf-eval``) re-scores a model file on the same held-out scenes without training."""
