pub use mtft_core::VERSION;
