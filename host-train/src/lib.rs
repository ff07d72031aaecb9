//! # host-train (not built yet)
//!
//! Will collect delayed MuJoCo experience through `firmware-sim`, train the RSSM world model
//! and actor-critic in candle (DA, undelayed, Memoryless, Stack, Wait, DA-inference), and
//! export `filter-core` blobs. Tracked in issue 4; nothing here is functional yet.
#![deny(missing_docs)]
