//! md4all datasets: manifests, the synthetic world, the easy/translated mixer and loading.
