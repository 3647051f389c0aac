"""Helpers shared by the tests (not tests themselves): tiny synthetic models and data, fault-injection
tools, the tiny study. Imported as `helpers.<module>` (pytest puts tests/ on sys.path)."""
