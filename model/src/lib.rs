//! duet's models and motion data.
