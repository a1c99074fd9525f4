//! The end-to-end tests: real `mergebed` processes, real Zenoh sessions on loopback or across
//! network namespaces the tests make, and the in-process simulator they are compared with. One
//! test binary (each links the whole stack, so ten of them cost minutes of linking), one module
//! per subject.

mod build;
mod hosts;
mod network;
mod python;
mod record;
mod report;
mod robots;
mod scale;
mod scale_net;
mod secure;
mod sim;
mod support;
mod zenoh;
