"""The follower: backends (sim or a real arm), command validation, the 1 kHz controller, the node.

`follower/node.py` is the process (`ar-puppeteer follower`); the other modules import no zenoh so
the controller and the validator can be driven and tested without a network.
"""
