"""The actor service: episodes on the run's task with the learner's latest weights.

    python -m services.actor --run run-42 --config cfg.json --connect tcp/127.0.0.1:7447

or, in Python, :func:`services.actor.service.run_actor`.
"""
