//! ForkGAN day→adverse-condition translators (md4all).
