"""Robot-side code: the paper's control laws, the reactive supervisor and the pure agent step."""
