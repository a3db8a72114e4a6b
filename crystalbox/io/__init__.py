"""The transport and log layer: the edge between the science core and the world.

- :mod:`crystalbox.io.bus`: the Zenoh adapter (sessions, the router, bus settings);
  Zenoh types stay inside it.
- :mod:`crystalbox.io.keys`: every key expression, built by functions.
- :mod:`crystalbox.io.protocol`: the messages on the bus, typed frozen dataclasses with
  one msgpack codec, checked against the receiver's limits.
- :mod:`crystalbox.io.limits`: what a receiver accepts of a problem and a law (its own
  limits, never the sender's).
- :mod:`crystalbox.io.dispatch`: farms evaluations out to workers and collects replies.
- :mod:`crystalbox.io.runlog`: the MCAP run and analysis logs (writer, reader, schemas).
- :mod:`crystalbox.io.processes`: starting, supervising and stopping child processes.
- :mod:`crystalbox.io.rundir`: the run directory: its lock, the log's placement (written as
  ``run.mcap.partial``, renamed into place once the run runs), files replaced atomically.

This layer imports the core (``crystalbox.*``) and never a service or the command line;
the core never imports it. Import the modules by their full names: importing this
package loads none of them, so that using one part does not pull in zenoh or mcap.
"""
