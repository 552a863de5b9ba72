"""The CAN contract: the DBC (the single source of truth), its codec with E2E protection, and SecOC."""
