"""Acquisition: raw QADA frames from the simulator or the receiver board.

* :mod:`lps.acquisition.frame` — ``RawFrameData`` ↔ ``lps.v1.RawFrame``.
* :mod:`lps.acquisition.frontend` — band-pass 2–75 kHz, programmable gain with the AGC of §3.1.2,
  12-bit ADC (``FrontEnd.acquire``).
* :mod:`lps.acquisition.sim_source` — ``SimulatedReceiver``: optical world + front end → frames and truth.
* :mod:`lps.acquisition.serial_source`, :mod:`lps.acquisition.board_protocol`,
  :mod:`lps.acquisition.emulator` — the receiver board over a serial link.
"""
