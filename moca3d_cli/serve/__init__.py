"""`moca3d serve`: the Predictor behind HTTP (app), gathering concurrent requests into one pass (batcher),
within limits that bound what a request may cost (limits), with a page at `/` (static/) and a small
standard-library client (client). The command itself is stages/serve.py; the contract is docs/serve.md.
"""
