"""The CAN interface contract between the magnetometer front end and the estimator.

Both sides of the bus use these modules: ``firmware_sim`` encodes and writes frames with them,
``hil`` reads and decodes them.  They live in ``hil`` so that the dependency runs one way
(``firmware_sim`` → ``hil``, never back):

* ``magnav.dbc`` — the interface definition (frames, signals, scaling), shipped as package data;
* :mod:`hil.can.layout` — the frames and signals of the fast path, checked against the DBC, the
  STATUS bits (:class:`~hil.can.layout.Status`) and the frame CRC;
* :mod:`hil.can.codec` — the fast-path encoder and the checking decoder
  (:class:`~hil.can.codec.SampleAssembler`) and the reject reasons
  (:class:`~hil.can.codec.RejectReason`); it re-exports :mod:`hil.can.layout`;
* :mod:`hil.can.candump` — ``frames.log`` in can-utils ``candump -L`` format, reader and writer.

Nothing here imports ``hil.estimation``, ``hil.io``, the command modules or ``firmware_sim``;
``python-can`` and ``cantools`` are imported lazily, inside the functions that need them.
"""
