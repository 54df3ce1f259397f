/* Test fixture: a shared library that is not a flow plugin. */
int answer(void) { return 42; }
