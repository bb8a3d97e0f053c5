//! vggt
