"""The query broker: the run's one EARLY rule, its demo budget, and the requests in flight.

Episode summaries come in from the actors; queries go out as requests to free, live
demonstrators and are resent (same query id) on timeout or worker loss; the learner's
acks settle them. The policy is the pure :class:`Dispatcher`; :mod:`.broker` wires it
to the bus, metrics and the run directory::

    python -m services.query_broker --run run-42 --config config.json \\
        --run-dir runs/run-42 --connect tcp/127.0.0.1:7447
"""

from services.query_broker.dispatcher import AckResult, Answered, BudgetExceeded, Dispatcher, Send

__all__ = ["AckResult", "Answered", "BudgetExceeded", "Dispatcher", "Send"]
