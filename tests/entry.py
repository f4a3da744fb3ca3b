"""A command-line entry point called in the test's process, as a subprocess result: its exit code and output."""

import contextlib
import io
import subprocess


def call(main, args, cwd=None) -> subprocess.CompletedProcess:
    """``main(args)`` (``jaxgrasp.cli.main`` or ``jaxgrasp_hand.cli.main``) with stdout and stderr captured, in
    ``cwd`` if given. The programs it compiles stay in this process for the next call."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.ExitStack() as stack:
        if cwd is not None:
            stack.enter_context(contextlib.chdir(cwd))
        stack.enter_context(contextlib.redirect_stdout(out))
        stack.enter_context(contextlib.redirect_stderr(err))
        code = main(list(args))
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())
