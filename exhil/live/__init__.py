"""Live views of a machine's telemetry: Foxglove over its WebSocket protocol, and a bench panel in the browser.

Both are Zenoh subscribers in their own processes, outside the loop (docs/live-views.md):

    channels.py        what a telemetry sample becomes on a Foxglove channel or in an MCAP file: topics,
                       JSON schemas, messages, and the channels derived from them (the 3D scene, the
                       log, the bus load). `exhil record` and `exhil foxglove` share it: one layout
                       serves a live run and a recording.
    scene.py           the boom, arm and bucket as the linkage puts them (foxglove.SceneUpdate and
                       foxglove.FrameTransforms from the plant's joint angles)
    layout.py          the Foxglove layout shipped as docs/foxglove-layout.json
    foxglove_bridge.py `exhil foxglove`: the Foxglove WebSocket server (foxglove-sdk)
    panel.py           `exhil panel`: one page on localhost (a Bokeh server), plots, state, operator buttons
    requests.py        the one function that sends an operator request to the ECU over Zenoh
    cli.py             the two commands, registered as exhil/telemetry/cli.py registers telemetry's
    soak.py            the panel's memory over a long run (a benchmark, not a test)
"""
