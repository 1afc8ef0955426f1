"""A Python that imports the scripts' libraries once, then runs each script in a forked child of it.

The tests run the real CLIs as a user does (`python script.py args`): the script's `__main__`, its
argv, its exit code, stdout and stderr. What a fresh interpreter pays before the script's first line
(torch, gymnasium, MuJoCo, tyro, h5py, tensorboard: 5-8 s on the project's 2-core machine, the
largest share of many end-to-end tests) is paid here once per pytest worker.

Protocol, one JSON line each way on stdin/stdout: the tests send {"script", "args", "cwd", "env",
"stdout", "stderr"}; this process forks, answers {"pid"} at once and {"returncode"} when the child
exits. The child leaves the pipes: its stdout and stderr go to the named files.
"""

import atexit
import json
import os
import runpy
import sys
import threading

import gymnasium  # noqa: F401
import h5py  # noqa: F401
import mujoco  # noqa: F401
import numpy  # noqa: F401
import torch
import torch.utils.tensorboard  # noqa: F401
import tyro  # noqa: F401

# A fork copies only the forking thread: a library thread started by an import would be lost in the
# child, holding whatever lock it held. None starts one (torch's pool starts at its first parallel op).
assert threading.active_count() == 1 and len(os.listdir("/proc/self/task")) == 1


def run_in_this_process(request: dict) -> None:
    """Become `python script args` in `cwd` with `env`: what follows the fork, in the child."""
    os.setsid()  # a group of its own: a timeout kills the script and whatever it started
    for fd, path in ((0, os.devnull), (1, request["stdout"]), (2, request["stderr"])):
        target = os.open(path, os.O_RDONLY if fd == 0 else os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(target, fd)
        os.close(target)
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    script = os.path.abspath(request["script"])
    sys.argv = [request["script"], *request["args"]]
    sys.path[0] = os.path.dirname(script)  # as `python script.py` puts the script's folder first
    code = 0
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as exit:  # as the interpreter takes it: None is 0, a message is printed, 1
        code = 0 if exit.code is None else exit.code
    except BaseException:  # noqa: BLE001 (whatever it is, printed as the interpreter prints it)
        sys.excepthook(*sys.exc_info())
        code = 1
    if not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    # The interpreter's own exit, less the teardown of every module (2 s of torch's here): the
    # script's threads joined, its atexit handlers run (tensorboard's, Ray's), the output flushed.
    threading._shutdown()
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def serve() -> None:
    for line in sys.stdin:
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:
            run_in_this_process(request)
        print(json.dumps({"pid": pid}), flush=True)
        _, status = os.waitpid(pid, 0)
        print(json.dumps({"returncode": os.waitstatus_to_exitcode(status)}), flush=True)


if __name__ == "__main__":
    serve()
