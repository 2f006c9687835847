//! iceoryx2 transport (in progress).
