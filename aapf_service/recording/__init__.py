"""Recordings of a cell's topics: MCAP files that replay and plot.

- :mod:`~aapf_service.recording.mcap_file`: the file format (channels, schemas, the planner's
  configuration), writing and reading it.
- :mod:`~aapf_service.recording.recorder`: ``aapf-record``, every topic of a namespace into a
  file.
- :mod:`~aapf_service.recording.replay`: ``aapf-replay``, a file back on the wire at its pace.
- :mod:`~aapf_service.recording.plots`: ``aapf-plot`` and the demo's figures, from the same
  series.

The file format needs the ``record`` extra (``pip install 'aapf[record]'``: the ``mcap``
package); the plots do not.
"""
