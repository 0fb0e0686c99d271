"""The HMI interface over Zenoh: key expressions under ``cellctl/<cell_id>/``, JSON payload schemas,
the server that bridges a supervisor to the network, and the client that `cellctl ctl` and
`cellctl status` use. docs/hmi.md is the reference any Zenoh client can drive a cell from.
"""
