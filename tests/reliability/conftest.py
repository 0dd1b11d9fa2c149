def pytest_configure(config):
    config.addinivalue_line("markers", "fault: kills a child process with SIGKILL mid-work (tests/reliability/test_faults.py)")
