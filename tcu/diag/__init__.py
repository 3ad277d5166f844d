"""Diagnostics of the TCU: a UDS server (ISO 14229-1) on ISO-TP (ISO 15765-2) with a DTC
memory driven by the TCU's fault reactions. Pure logic (``server``, ``services``,
``dtc_memory``, ``routine``) apart from the transport glue (``transport``) and the file
store (``nvm``); docs/diagnostics.md has the services, DIDs, DTCs and the seed/key."""
