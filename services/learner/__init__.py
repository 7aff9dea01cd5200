"""The learner service: SAC on what actors and demonstrators send, at a fixed update-to-data ratio.

    python -m services.learner --run run-42 --config cfg.json --run-dir runs/run-42 \\
        --connect tcp/127.0.0.1:7447

or, in Python, :func:`services.learner.service.run_learner`.
"""
