"""The BITNAZA contract: topic names, types, units, frames, QoS and typed message helpers."""
