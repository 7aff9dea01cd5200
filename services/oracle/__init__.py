"""Demonstrators: processes that answer the broker's demo requests with whole episodes.

Each declares the liveliness role ``demonstrator`` with its worker id, takes
:class:`~services.messages.DemoRequest` on ``keys.demo_request(worker_id)`` and answers
with a :class:`~services.messages.Demo`, resent until the learner's ack: the RRT* worker
(:mod:`.rrt_worker`) and the human teaching station (:mod:`services.teaching`, a web page
a person drives), both behind ``--kind``::

    python -m services.oracle --kind rrt --run run-42 --connect tcp/127.0.0.1:7447
    python -m services.oracle --kind human --run run-42 --connect tcp/127.0.0.1:7447 --port 0
"""
