//! md4all depth estimation: baseline, md4all-AD, md4all-DD, supervised.
