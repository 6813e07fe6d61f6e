//! liploc-faults' integration tests in one binary: the short fault-injection run and the
//! quickstart document run, both on the stage binaries of the workspace.

mod binaries;
mod quickstart;
mod short;
