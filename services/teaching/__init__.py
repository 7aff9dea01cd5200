"""The human teaching station: a person in a browser answers the broker's demo requests.

A station is one more demonstrator of a run (liveliness role ``demonstrator``, of kind
``person``), shown only while someone has its page open::

    early oracle --kind human --run run-42 --config runs/run-42/config.json \\
        --connect tcp/127.0.0.1:7447 --port 0
    # teaching station human-1234 (guided): http://127.0.0.1:41234/?token=...

Modules: :mod:`.session` steps a person's episodes in the real env; :mod:`.protocol`
checks what the page sends; :mod:`.station` is the bus side and the page's state;
:mod:`.app` the token-guarded FastAPI app; :mod:`.server` the process. The page is
``static/`` (HTML, JS and CSS, no build step). See docs/teaching.md.
"""
