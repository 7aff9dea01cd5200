"""Demonstrators: processes that answer the broker's demo requests with whole episodes.

Each declares the liveliness role ``demonstrator`` with its worker id, takes
:class:`~services.messages.DemoRequest` on ``keys.demo_request(worker_id)`` and answers
with a :class:`~services.messages.Demo`, resent until the learner's ack. Today there is
the RRT* worker (:mod:`.rrt_worker`); the human teaching station joins on the same
interface::

    python -m services.oracle --kind rrt --run run-42 --connect tcp/127.0.0.1:7447
"""
