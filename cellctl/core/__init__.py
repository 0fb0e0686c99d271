"""The bottom layer of cellctl: errors, value types, geometry, the cell's vocabularies and a clock.

Everything else imports from here and nothing here imports anything of cellctl's but itself: it
depends on numpy alone, so a driver, a planner or a test can use any of it without pulling in the
runtime.
"""
