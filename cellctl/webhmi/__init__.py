"""The operator's screen: `cellctl hmi`, a web page served on loopback by a separate process that is
a Zenoh client of one or several cells, built only on the documented keys of docs/hmi.md (so it is
also the proof that a third-party HMI can be written from the docs). It never imports the
supervisor or the simulated devices."""
