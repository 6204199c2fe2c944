//! Generated fairgne.v1 protocol (to be written).
