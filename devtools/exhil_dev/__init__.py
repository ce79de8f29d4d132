"""excavator-hil's development tools: what the project's tests and its developers run, which a machine
running the gateway never needs (so not in the runtime packages). Installed by the test command
(hil_tests/run) or `pip install -e devtools`.

    python -m exhil_dev.uml -- CMD       run CMD on a real kernel with vcan0 (user-mode Linux); `exhil uml`
"""
