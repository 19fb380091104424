"""`spom serve`: the model behind HTTP for robot programs (FastAPI + uvicorn, `spom[serve]`).

app.py holds the endpoints and limits, worker.py the one thread that runs the model (and
micro-batches concurrent requests), sessions.py the open streams. Nothing is imported here:
`spom.serve.app` needs the optional extra.
"""
